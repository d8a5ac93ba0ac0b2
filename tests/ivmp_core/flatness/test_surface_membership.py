"""The on-surface test (ivmp_core.flatness.surface_membership) on simulated deformed panels."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.flatness.surface_membership import (
    SurfaceParams,
    SurfaceSelectionParams,
    select_surface,
)
from ivmp_core.simulation.scene import SceneParams, build_scene

KINDS = ("bow", "twist", "waves", "dent", "random")


def _panel(
    kind: str, seed: int, noise_mm: float = 0.02
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Panel targets of the default scene with `kind` at its default amplitude, measured with
    `noise_mm` per axis; bar targets (which sit 12 mm off) are left out."""
    scene = build_scene(SceneParams.model_validate({"deformation": {"kind": kind}, "seed": seed}))
    on = scene.kind == "panel"
    rng = np.random.default_rng(seed)
    xyz = scene.centre_mm[on] + rng.normal(0.0, noise_mm, (int(on.sum()), 3))
    return [str(t) for t in scene.target_id[on]], xyz, scene.normal[on]


def _raise(ids, xyz, normal, picks, heights_mm, seed):  # type: ignore[no-untyped-def]
    """Copies of targets `picks` lifted along the surface normal by `heights_mm` (new ids)."""
    rng = np.random.default_rng(seed)
    lift = normal[picks] * np.asarray(heights_mm)[:, None]
    lifted = xyz[picks] + lift + rng.normal(0, 0.02, (len(picks), 3))
    new_ids = [f"raised{i}" for i in range(len(picks))]
    return ids + new_ids, np.vstack([xyz, lifted]), new_ids


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_surface_target_is_excluded_and_raised_ones_are(kind: str, seed: int) -> None:
    ids, xyz, normal = _panel(kind, seed)
    sel = select_surface(ids, xyz, SurfaceSelectionParams())
    assert sel.on_surface.all(), {t: sel.reasons[t] for t in sel.reasons}
    # Raised targets (a fixture 200 mm off, a stand-off of 5 mm) at random places.
    rng = np.random.default_rng(100 + seed)
    picks = list(rng.choice(len(ids), 5, replace=False))
    all_ids, all_xyz, raised = _raise(
        ids, xyz, normal, picks, [5.0, 5.0, 200.0, 200.0, 200.0], seed
    )
    sel = select_surface(all_ids, all_xyz, SurfaceSelectionParams())
    assert sorted(t for t, on in zip(all_ids, sel.on_surface, strict=True) if not on) == raised
    assert all("off the surface" in sel.reasons[t] for t in raised)


def test_overrides_and_their_errors() -> None:
    ids, xyz, normal = _panel("bow", 0)
    ids, xyz, raised = _raise(ids, xyz, normal, [3], [200.0], 0)
    p = SurfaceSelectionParams(include=(raised[0],), exclude=(ids[0],))
    sel = select_surface(ids, xyz, p)
    assert sel.on_surface[-1] and not sel.on_surface[0]
    assert sel.reasons == {ids[0]: "flatness.exclude"}
    off = select_surface(ids, xyz, SurfaceSelectionParams(surface=SurfaceParams(select=False)))
    assert off.on_surface.all()
    with pytest.raises(InputError, match="not measured: nope"):
        select_surface(ids, xyz, SurfaceSelectionParams(exclude=("nope",)))
    with pytest.raises(InputError, match="both name"):
        select_surface(ids, xyz, SurfaceSelectionParams(exclude=(ids[1],), include=(ids[1],)))


def test_large_bow_stays_whole_with_the_plane_limit_exceeded() -> None:
    # A 10 mm bow: far beyond the 3 mm limit about a plane, yet smooth: nothing is excluded.
    scene = build_scene(SceneParams.model_validate({"deformation": {"amplitude_mm": 10.0}}))
    on = scene.kind == "panel"
    ids = [str(t) for t in scene.target_id[on]]
    sel = select_surface(ids, scene.centre_mm[on], SurfaceSelectionParams())
    assert sel.on_surface.all()
