"""Pooled centre noise (`ivmp_core.targets.centre_noise`) and the sharp-edge filter."""

from __future__ import annotations

import numpy as np
from target_scenes import SceneTarget, render_scene

from ivmp_core.targets.centre_noise import MIN_POOL, pool_centre_noise
from ivmp_core.targets.code_ring import NO_RING
from ivmp_core.targets.detection import ExtractionParams, extract_targets
from ivmp_core.targets.ellipse_fit import Ellipse
from ivmp_core.targets.measurement import MeasuredTarget


def _target(var: float, dof: float, minor: float, contrast: float = 100.0) -> MeasuredTarget:
    unit = np.eye(2) * (2.0 / 60.0)  # a circle with 60 edge points
    return MeasuredTarget(
        ellipse=Ellipse(0.0, 0.0, minor, minor, 0.0),
        cov=unit * var,
        quality=1.0,
        contrast=contrast,
        snr=50.0,
        residual_px=0.05,
        edge_width_px=2.0,
        peak_ratio=1.0,
        n_edge_points=60,
        polarity="light",
        is_donut=False,
        ring=NO_RING,
        saturated=False,
        marginal=False,
        edge_var_px2=var,
        edge_var_dof=dof,
        cov_unit=unit,
    )


def test_pooling_removes_the_understatement_of_scattered_own_estimates() -> None:
    """Own 8-dof variance estimates, each unbiased, understate the error where they came out
    small: the RMS of error / sigma is ~1.15 and the tail is heavy. Shrunk toward the image's
    pooled model it is ~1, and a dot whose residuals really are large keeps a large sigma."""
    rng = np.random.default_rng(3)
    n = 4000
    # Two dot sizes whose true per-point variances differ by 4x (the pool is by size).
    minor = np.where(np.arange(n) % 2 == 0, 3.0, 9.0)
    true_var = np.where(minor < 5, 0.004, 0.001)
    own = true_var * rng.chisquare(8, n) / 8
    targets = [_target(v, 8.0, b) for v, b in zip(own, minor, strict=True)]
    err = rng.normal(size=(n, 2)) * np.sqrt(true_var * 2.0 / 60.0)[:, None]

    def z_rms(ts: list[MeasuredTarget]) -> float:
        sig = np.sqrt(np.array([t.cov[0, 0] for t in ts]))
        return float(np.sqrt(np.mean((err / sig[:, None]) ** 2)))

    assert z_rms(targets) > 1.12  # each dot's own estimate alone (sigma_scale 1)
    pooled = pool_centre_noise(targets, prior_dof=8.0, sigma_scale=1.0)
    assert 0.93 < z_rms(pooled) < 1.07
    for size in (3.0, 9.0):  # honest per size, not on average only
        sel = [i for i in range(n) if minor[i] == size]
        sig = np.sqrt(np.array([pooled[i].cov[0, 0] for i in sel]))
        assert 0.9 < np.sqrt(np.mean((err[sel] / sig[:, None]) ** 2)) < 1.1
    # A dot on texture (own variance 10x its size's) keeps most of its large sigma.
    bad = targets[:20] + [_target(0.04, 8.0, 3.0)]
    out = pool_centre_noise(bad, prior_dof=8.0, sigma_scale=1.0)
    assert out[-1].cov[0, 0] > 0.5 * bad[-1].cov[0, 0]
    # Too few dots to pool, or pooling off: each keeps its own estimate.
    few = targets[: MIN_POOL - 1]
    assert pool_centre_noise(few, 8.0, 1.0) == few
    assert pool_centre_noise(targets[:50], 0.0, 1.0) == targets[:50]


def _grid(n_u: int, n_v: int) -> list[SceneTarget]:
    return [
        SceneTarget(np.array([u, v, 2500.0]), np.array([0.0, 0.0, -1.0]), 8.0)
        for u in np.linspace(-250, 250, n_u)
        for v in np.linspace(-160, 160, n_v)
    ]


def test_a_dot_with_an_edge_far_sharper_than_the_others_is_dropped() -> None:
    """A dot darkened inside a flash hot spot shows the sharp outline of its rim, not the
    lens's blur: kept, its centre was off by ~0.17 px on MMVII's panel. Blur the frame but
    not one dot: that dot goes, counted, and the others stay."""
    targets = _grid(5, 4)
    blurred, truth = render_scene(1000, 700, targets, blur_sigma_px=1.3, seed=1)
    sharp, _ = render_scene(1000, 700, targets, blur_sigma_px=0.0, seed=1)
    u, v = np.rint(truth["uv_px"][7]).astype(int)
    image = blurred.copy()
    image[v - 25 : v + 26, u - 25 : u + 26] = sharp[v - 25 : v + 26, u - 25 : u + 26]
    found = extract_targets(image, ExtractionParams(code_bits=0))
    dist = np.hypot(found.targets.u_px - u, found.targets.v_px - v)
    assert dist.min() > 5, "the sharp dot was kept"
    assert found.rejected.get("edge unlike its neighbours") == 1
    assert len(found.targets) == len(targets) - 1
    off = extract_targets(image, ExtractionParams(code_bits=0, min_edge_width_vs_neighbours=0))
    assert len(off.targets) == len(targets)
