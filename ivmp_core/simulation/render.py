"""Physically plausible images of the antenna scene from a camera pose, with exact truth.

Signal chain, in electrons per pixel: a dim, textured, Lambertian panel, floor and hall lit
by the ring flash (ray-cast on a coarse grid and interpolated: it carries no geometry that
anyone measures); the invar scale bars as dark strips; then every target, only inside its
own tile, with exact area anti-aliasing (`ivmp_core.simulation.raster`) of the retro-reflective dot,
the code ring and the black mask, mapped through the camera's true distortion, composited
far to near and blurred by the target's own PSF; finally noise and quantisation
(`ivmp_core.simulation.imaging`). The full 29 Mpx frame is touched only by the background
interpolation and the sensor stage.

Truth per image (`RenderResult`): the exact ``cam_from_world`` used and, per target, three
centres, because a circle's image is an ellipse whose centre is *not* the image of the
circle's centre (perspective eccentricity, up to ~0.1 px for large oblique targets):

- ``u_px, v_px``: image of the target's 3D centre (what bundle adjustment models);
- ``ue_px, ve_px``: distorted image of the centre of the projected ellipse (what an ellipse
  fit converges to);
- ``uc_px, vc_px``: area centroid of the dot's distorted image (what an intensity-weighted
  centroid of the uniformly bright dot converges to; within ~0.004 px of ``ue`` here).

One signal chain, read top to bottom (light -> optics -> sensor -> quantisation): ~410 lines
kept together so that every noise term is seen beside the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from ivmp_core.geometry.camera_model import CameraIntrinsics, Rig, distort, project, undistort
from ivmp_core.geometry.kinematics import invert
from ivmp_core.simulation.imaging import RenderParams, expose, point_spread, retro_gain, vignette
from ivmp_core.simulation.raster import TargetShape, target_coverage
from ivmp_core.simulation.scene import Scene


@dataclass(frozen=True)
class RenderResult:
    """``image`` (H, W) uint8 or uint16; ``truth`` DataFrame (see `render_view`);
    ``cam_from_world`` 4x4 float64 pose used."""

    image: np.ndarray
    truth: pd.DataFrame
    cam_from_world: np.ndarray


def _texture(x: np.ndarray, z: np.ndarray, seed: int) -> np.ndarray:
    """Panel texture in [-1, 1]: a honeycomb-scale weave plus seeded mottling (mm in)."""
    rng = np.random.default_rng([seed, 7])
    t = 0.35 * np.sin(2 * np.pi * x / 173.0) * np.sin(2 * np.pi * z / 191.0)
    lam = np.exp(rng.uniform(np.log(250.0), np.log(3000.0), 8))
    ang = rng.uniform(0, np.pi, 8)
    ph = rng.uniform(0, 2 * np.pi, 8)
    for k in range(8):
        kx, kz = 2 * np.pi / lam[k] * np.cos(ang[k]), 2 * np.pi / lam[k] * np.sin(ang[k])
        t = t + 0.08 * np.cos(kx * x + kz * z + ph[k])
    return np.clip(t, -1.0, 1.0)


def _background(
    scene: Scene, camera: CameraIntrinsics, cam_from_world: np.ndarray, p: RenderParams
) -> np.ndarray:
    """(H, W) float32 electrons of panel, floor and hall, on a coarse grid then interpolated."""
    w, h = camera.width_px, camera.height_px
    lw, lh = -(-w // p.background_binning), -(-h // p.background_binning)
    u = (np.arange(lw) + 0.5) * (w / lw) - 0.5
    v = (np.arange(lh) + 0.5) * (h / lh) - 0.5
    uu, vv = np.meshgrid(u, v)
    xd = np.stack([(uu - camera.cx_px) / camera.fx_px, (vv - camera.cy_px) / camera.fy_px], -1)
    xy = undistort(xd.reshape(-1, 2), camera.dist, iterations=6).reshape(lh, lw, 2)
    world_from_cam = invert(cam_from_world)
    o = world_from_cam[:3, 3]
    d = np.concatenate([xy, np.ones((lh, lw, 1))], -1) @ world_from_cam[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = np.where(np.abs(d[..., 1]) > 1e-12, -o[1] / d[..., 1], np.inf)
        t_floor = np.where(d[..., 2] < -1e-12, -o[2] / d[..., 2], np.inf)
    t_plane = np.where(t_plane > 0, t_plane, np.inf)
    t_hit = np.minimum(t_plane, t_floor)
    hit = o + np.where(np.isfinite(t_hit), t_hit, 0.0)[..., None] * d
    z0 = scene.params.antenna.bottom_mm
    on_panel = np.zeros((lh, lw), dtype=bool)
    for u0, u1, v0, v1 in scene.panels_uv:
        on_panel |= (
            (hit[..., 0] >= u0)
            & (hit[..., 0] <= u1)
            & (hit[..., 2] >= z0 + v0)
            & (hit[..., 2] <= z0 + v1)
        )
    on_panel &= (t_plane <= t_floor) & np.isfinite(t_plane)
    on_floor = (t_floor < t_plane) & np.isfinite(t_floor)
    rng_mm = np.minimum(t_plane, t_floor)
    falloff = (p.reference_range_mm / np.where(np.isfinite(rng_mm), rng_mm, 1e9)) ** 2
    tex = _texture(hit[..., 0], np.where(on_floor, hit[..., 1], hit[..., 2]), scene.params.seed)
    cos_panel = np.abs(d[..., 1])
    cos_floor = np.abs(d[..., 2])
    img = np.where(
        on_panel,
        p.panel_e * cos_panel * falloff * (1 + p.texture_contrast * tex),
        np.where(
            on_floor,
            p.floor_e * cos_floor * falloff * (1 + 0.5 * p.texture_contrast * tex),
            p.far_e,
        ),
    )
    img *= vignette(xy, p)
    return cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def ellipse_truth(
    scene: Scene, camera: CameraIntrinsics, cam_from_world: np.ndarray
) -> pd.DataFrame:
    """Exact image geometry of every target's dot in front of the camera.

    Returns:
        DataFrame with ``target_id`` int64; ``u_px, v_px`` (image of the 3D centre),
        ``ue_px, ve_px`` (distorted image of the projected ellipse's centre), ``uc_px, vc_px``
        (area centroid of the dot's distorted image: what an ideal intensity-weighted
        centroid of a uniform dot converges to), ``major_px,
        minor_px`` (semi-axes of the ellipse in ideal pixels), ``angle_deg`` (major axis from +u
        towards +v, (-90, 90]), ``depth_mm``, ``range_mm``, ``incidence_deg`` float64.
    """
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    c = scene.centre_mm @ r.T + t
    n = scene.normal @ r.T
    e1 = scene.axis_x @ r.T
    e2 = np.cross(n, e1)
    rng = np.linalg.norm(c, axis=1)
    cos_inc = -np.einsum("ij,ij->i", c, n) / rng
    # The whole dot in front of the camera (else its image is no ellipse) and facing it.
    nearest_z = c[:, 2] - scene.radius_mm * np.sqrt(np.clip(1.0 - n[:, 2] ** 2, 0.0, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = (c[:, :2] ** 2).sum(axis=1) / c[:, 2] ** 2
    keep = (nearest_z > 1.0) & (cos_inc > 1e-3) & (r2 <= camera.max_field_r2)
    kmat = camera.matrix
    rows = []
    for i in np.flatnonzero(keep):
        hmat = kmat @ np.stack([e1[i], e2[i], c[i]], axis=1)
        hinv = np.linalg.inv(hmat)
        q = hinv.T @ np.diag([1.0, 1.0, -(scene.radius_mm[i] ** 2)]) @ hinv
        a, b = q[:2, :2], q[:2, 2]
        centre = -np.linalg.solve(a, b)
        kappa = centre @ a @ centre - q[2, 2]
        evals, evecs = np.linalg.eigh(a / kappa)
        major_dir = evecs[:, 0]
        ang = np.degrees(np.arctan2(major_dir[1], major_dir[0]))
        ang = ang - 180.0 if ang > 90.0 else ang + 180.0 if ang <= -90.0 else ang
        rows.append((i, centre, 1 / np.sqrt(evals[0]), 1 / np.sqrt(evals[1]), ang))
    idx = np.array([row[0] for row in rows], dtype=np.int64)
    ideal = np.array([row[1] for row in rows]).reshape(-1, 2)
    xy = np.stack(
        [(ideal[:, 0] - camera.cx_px) / camera.fx_px, (ideal[:, 1] - camera.cy_px) / camera.fy_px],
        1,
    )
    xd = distort(xy, camera.dist)
    uv, depth = project(scene.centre_mm[idx], cam_from_world, camera)
    # Area centroid of the dot's distorted image, from its rim as a fine polygon (Green).
    theta = np.linspace(0.0, 2.0 * np.pi, 513)[:-1]
    rim = c[idx, None, :] + scene.radius_mm[idx, None, None] * (
        np.cos(theta)[None, :, None] * e1[idx, None, :]
        + np.sin(theta)[None, :, None] * e2[idx, None, :]
    )
    rim_d = distort((rim[..., :2] / rim[..., 2:3]).reshape(-1, 2), camera.dist).reshape(-1, 512, 2)
    x, y = camera.fx_px * rim_d[..., 0] + camera.cx_px, camera.fy_px * rim_d[..., 1] + camera.cy_px
    x1, y1 = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * y1 - x1 * y
    area6 = 3.0 * cross.sum(axis=1)
    return pd.DataFrame(
        {
            "target_id": scene.target_id[idx].astype(np.int64),
            "u_px": uv[:, 0],
            "v_px": uv[:, 1],
            "ue_px": camera.fx_px * xd[:, 0] + camera.cx_px,
            "ve_px": camera.fy_px * xd[:, 1] + camera.cy_px,
            "uc_px": ((x + x1) * cross).sum(axis=1) / area6,
            "vc_px": ((y + y1) * cross).sum(axis=1) / area6,
            "major_px": np.array([row[2] for row in rows], dtype=float),
            "minor_px": np.array([row[3] for row in rows], dtype=float),
            "angle_deg": np.array([row[4] for row in rows], dtype=float),
            "depth_mm": depth,
            "range_mm": rng[idx],
            "incidence_deg": np.degrees(np.arccos(np.clip(cos_inc[idx], -1.0, 1.0))),
        }
    )


def _draw_bars(
    img: np.ndarray,
    scene: Scene,
    camera: CameraIntrinsics,
    cam_from_world: np.ndarray,
    p: RenderParams,
) -> None:
    """Composite each scale bar's top face (a dark strip) into ``img`` in place."""
    h, w = img.shape
    cam_pos = invert(cam_from_world)[:3, 3]
    for bar in scene.bars:
        f = bar.face_mm
        tt = np.linspace(0.0, 1.0, 33)[:, None]
        outline = np.vstack([f[0] + tt * (f[1] - f[0]), (f[3] + tt * (f[2] - f[3]))[::-1]])
        uv, depth = project(outline, cam_from_world, camera)
        if np.any(depth <= 1.0) or np.any(~np.isfinite(uv)):
            continue
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        pts = np.round((uv - [x0, y0]) * 16.0).astype(np.int32)
        cv2.fillPoly(mask, [pts], 255, lineType=cv2.LINE_AA, shift=4)
        centre = f.mean(axis=0)
        normal = np.cross(f[1] - f[0], f[3] - f[0])
        ray = cam_pos - centre
        cos_i = abs(normal @ ray) / (np.linalg.norm(normal) * np.linalg.norm(ray))
        xy_c = cam_from_world[:3, :3] @ centre + cam_from_world[:3, 3]
        vig = float(vignette(xy_c[:2] / xy_c[2], p))
        level = p.bar_e * cos_i * (p.reference_range_mm / np.linalg.norm(ray)) ** 2 * vig
        m = mask.astype(np.float32) / 255.0
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1.0 - m) + np.float32(level) * m


@dataclass(frozen=True)
class _Tile:
    """Where one target is drawn: pixel box [x0, x1) x [y0, y1), its PSF, corner lattice."""

    j: int
    box: tuple[int, int, int, int]
    inside: bool
    psf: np.ndarray | None


def _tiles(
    rim_uv: np.ndarray,
    ok: np.ndarray,
    cos_inc: np.ndarray,
    depth: np.ndarray,
    camera: CameraIntrinsics,
    p: RenderParams,
) -> list[_Tile]:
    """Pixel boxes of the targets' masks (+ PSF margin) that reach the image."""
    w, h = camera.width_px, camera.height_px
    out = []
    cos_min = np.cos(np.radians(88.0))
    for j in np.flatnonzero(ok & (cos_inc > cos_min)):
        lo0 = np.floor(rim_uv[j].min(axis=0)).astype(int)
        hi0 = np.ceil(rim_uv[j].max(axis=0)).astype(int) + 1
        if hi0[0] < -50 or hi0[1] < -50 or lo0[0] > w + 50 or lo0[1] > h + 50:
            continue
        psf = point_spread(float(depth[j]), camera, p)
        margin = (psf.shape[0] // 2 if psf is not None else 0) + 2
        lo, hi = lo0 - margin, hi0 + margin
        box = (max(int(lo[0]), 0), max(int(lo[1]), 0), min(int(hi[0]), w), min(int(hi[1]), h))
        if box[0] < box[2] and box[1] < box[3]:
            inside = bool(lo[0] >= 0 and lo[1] >= 0 and hi[0] <= w and hi[1] <= h)
            out.append(_Tile(int(j), box, inside, psf))
    return out


def _corner_lattices(tiles: list[_Tile], camera: CameraIntrinsics) -> list[np.ndarray]:
    """Undistorted normalised coordinates (h+1, w+1, 2) of each tile's pixel corners.

    The distortion is inverted exactly (batched Newton, all tiles at once) on every second
    corner and interpolated linearly in between: the map's curvature (~6 k1 r / f^2 per px)
    makes that midpoint error ~1e-5 px, far below anything measured, at a quarter of the cost.
    """
    shapes, pts = [], []
    for tile in tiles:
        x0, y0, x1, y1 = tile.box
        cw, ch = -(-(x1 - x0) // 2) + 1, -(-(y1 - y0) // 2) + 1
        uu, vv = np.meshgrid(x0 - 0.5 + 2.0 * np.arange(cw), y0 - 0.5 + 2.0 * np.arange(ch))
        shapes.append((ch, cw))
        pts.append(
            np.stack(
                [
                    (uu.ravel() - camera.cx_px) / camera.fx_px,
                    (vv.ravel() - camera.cy_px) / camera.fy_px,
                ],
                1,
            )
        )
    if not pts:
        return []
    flat = undistort(np.concatenate(pts), camera.dist)
    bounds = np.cumsum([0] + [a * b for a, b in shapes])
    out = []
    for k, tile in enumerate(tiles):
        ch, cw = shapes[k]
        coarse = flat[bounds[k] : bounds[k + 1]].reshape(ch, cw, 2)
        full = np.empty((2 * ch - 1, 2 * cw - 1, 2))
        full[::2, ::2] = coarse
        full[1::2, ::2] = 0.5 * (coarse[:-1] + coarse[1:])
        full[:, 1::2] = 0.5 * (full[:, :-2:2] + full[:, 2::2])
        x0, y0, x1, y1 = tile.box
        out.append(full[: y1 - y0 + 1, : x1 - x0 + 1])
    return out


def render_view(
    scene: Scene,
    camera: CameraIntrinsics,
    cam_from_world: np.ndarray,
    params: RenderParams,
    seed: int,
) -> RenderResult:
    """Render one camera's image of ``scene`` from ``cam_from_world`` (pure, seeded).

    Returns:
        `RenderResult` with ``image`` (H, W) uint8/uint16 and ``truth``: one row per target
        whose tile reaches the image: the `ellipse_truth` columns plus ``code_id`` Int64
        (NA when uncoded), ``kind`` str, ``signal_e`` float64 (retro irradiance at the centre,
        before noise; may exceed the full well), ``in_image`` bool (whole sticker and its
        blur inside the frame).
    """
    p = params
    cam_from_world = np.asarray(cam_from_world, dtype=float)
    img = _background(scene, camera, cam_from_world, p)
    _draw_bars(img, scene, camera, cam_from_world, p)
    truth = ellipse_truth(scene, camera, cam_from_world)
    order = np.argsort(scene.target_id)
    idx = order[np.searchsorted(scene.target_id, truth["target_id"].to_numpy(), sorter=order)]
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    c = scene.centre_mm[idx] @ r.T + t
    n = scene.normal[idx] @ r.T
    e1 = scene.axis_x[idx] @ r.T
    e2 = np.cross(n, e1)
    theta = np.linspace(0.0, 2.0 * np.pi, 33)[:-1]
    rim = c[:, None, :] + scene.mask_radius_mm[idx, None, None] * (
        np.cos(theta)[None, :, None] * e1[:, None, :]
        + np.sin(theta)[None, :, None] * e2[:, None, :]
    )
    ok = np.all(rim[..., 2] > 1.0, axis=1)
    rim_r2 = np.where(
        rim[..., 2] > 1.0,
        (rim[..., :2] ** 2).sum(axis=-1) / np.maximum(rim[..., 2], 1.0) ** 2,
        np.inf,
    )
    ok &= np.all(rim_r2 <= camera.max_field_r2, axis=1)
    rim_uv = np.zeros(rim.shape[:2] + (2,))
    rim_d = distort((rim[ok, :, :2] / rim[ok, :, 2:3]).reshape(-1, 2), camera.dist)
    rim_uv[ok] = (rim_d * [camera.fx_px, camera.fy_px] + [camera.cx_px, camera.cy_px]).reshape(
        -1, 32, 2
    )
    cos_inc = np.cos(np.radians(truth["incidence_deg"].to_numpy()))
    falloff = (p.reference_range_mm / truth["range_mm"].to_numpy()) ** 2
    l_retro = p.retro_e * retro_gain(cos_inc, p) * falloff
    l_mask = p.mask_e * cos_inc * falloff

    tiles = _tiles(rim_uv, ok, cos_inc, c[:, 2], camera, p)
    lattices = _corner_lattices(tiles, camera)
    ring = scene.ring
    signal = np.zeros(len(idx))
    drawn = np.zeros(len(idx), dtype=bool)
    in_image = np.zeros(len(idx), dtype=bool)
    # Far to near, so that a nearer sticker covers a farther one where they overlap.
    for k in np.argsort([-c[tile.j, 2] for tile in tiles], kind="stable"):
        tile, cxy = tiles[k], lattices[k]
        j, (x0, y0, x1, y1) = tile.j, tile.box
        i = idx[j]
        coded = bool(scene.code_id[i] > 0)
        rad = float(scene.radius_mm[i])
        shape = TargetShape(
            radius_mm=rad,
            mask_radius_mm=float(scene.mask_radius_mm[i]),
            ring_inner_mm=rad * ring.inner_radius_ratio if coded else 0.0,
            ring_outer_mm=rad * ring.outer_radius_ratio if coded else 0.0,
            sectors=scene.sectors(int(scene.code_id[i])) if coded else None,
        )
        face_from_norm = np.linalg.inv(np.stack([e1[j], e2[j], c[j]], axis=1))
        retro, sticker = target_coverage(cxy, face_from_norm, shape, p.supersample)
        centre_xy = 0.25 * (cxy[:-1, :-1] + cxy[:-1, 1:] + cxy[1:, :-1] + cxy[1:, 1:])
        vig = vignette(centre_xy, p).astype(np.float32)
        tile_img = img[y0:y1, x0:x1]
        new = tile_img * (1.0 - sticker) + vig * (
            np.float32(l_retro[j]) * retro + np.float32(l_mask[j]) * (sticker - retro)
        )
        if tile.psf is not None:
            new = cv2.filter2D(new, -1, tile.psf, borderType=cv2.BORDER_REPLICATE)
        img[y0:y1, x0:x1] = new
        drawn[j], in_image[j] = True, tile.inside
        signal[j] = l_retro[j] * float(vignette(c[j, :2] / c[j, 2], p))

    image = expose(img, p, np.random.default_rng(seed))
    code = scene.code_id[idx]
    out = truth.assign(
        code_id=pd.array(np.where(code > 0, code, 0), dtype="Int64"),
        kind=scene.kind[idx].astype(str),
        signal_e=signal,
        in_image=in_image,
    )
    out.loc[code == 0, "code_id"] = pd.NA
    return RenderResult(
        image=image, truth=out[drawn].reset_index(drop=True), cam_from_world=cam_from_world
    )


def render_rig(
    scene: Scene, rig: Rig, world_from_rig: np.ndarray, params: RenderParams, seed: int
) -> dict[str, RenderResult]:
    """Render both cameras of the rig at ``world_from_rig``; independent seeded noise each."""
    seeds = np.random.SeedSequence(seed).generate_state(2)
    rig_from_world = invert(np.asarray(world_from_rig, dtype=float))
    return {
        cam: render_view(
            scene, rig.intrinsics(cam), rig.cam_from_rig(cam) @ rig_from_world, params, int(s)
        )
        for cam, s in zip(("main", "assistant"), seeds, strict=True)
    }
