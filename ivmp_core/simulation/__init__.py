"""The simulated world: antenna scene with targets and scale bars, its deformation, and the renderer.

Exposes `scene`, `deformation`, `raster` (exact area coverage), `imaging` (blur, noise, exposure), `render`."""
