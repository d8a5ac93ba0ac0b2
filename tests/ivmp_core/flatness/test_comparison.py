"""Rigid fit, target matching (coded by ID, uncoded by position) and repeatability spread."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ivmp_core.errors import InputError
from ivmp_core.flatness.comparison import fit_rigid, match_targets, repeatability
from tests.ivmp_core.flatness.flatness_cases import deformed_panel


def _ids(n: int, n_coded: int) -> list[str]:
    return [str(i + 1) for i in range(n_coded)] + [f"u{i:04d}" for i in range(n - n_coded)]


def test_fit_rigid_recovers_a_known_motion() -> None:
    pts = deformed_panel("bow", n=50, seed=1)
    rot = Rotation.from_euler("xyz", [10, -5, 30], degrees=True).as_matrix()
    moved = pts @ rot.T + np.array([100.0, -2000.0, 5.0])
    fit = fit_rigid(pts, moved)
    np.testing.assert_allclose(fit.R, rot, atol=1e-12)
    assert fit.rmse_mm.max() < 1e-9
    noisy = moved + np.random.default_rng(0).normal(0, 0.01, moved.shape)
    assert fit_rigid(pts, noisy).rmse_mm == pytest.approx([0.01] * 3, rel=0.2)


def test_uncoded_labels_are_matched_by_position() -> None:
    pts = deformed_panel("waves", n=80, seed=2)
    ids = _ids(80, 20)
    rng = np.random.default_rng(1)
    perm = np.concatenate([np.arange(20), 20 + rng.permutation(60)])
    rot = Rotation.from_euler("z", 3, degrees=True).as_matrix()
    other = pts[perm] @ rot.T + 50.0 + rng.normal(0, 0.01, (80, 3))
    ri, pi = match_targets(ids, pts, ids, other)  # same labels, different targets behind them
    assert len(ri) == 80
    np.testing.assert_array_equal(perm[pi], ri)
    with pytest.raises(InputError, match="3 targets in common by ID"):
        match_targets(ids[:3] + ids[20:], pts[list(range(3)) + list(range(20, 80))], ids, other)


def test_repeatability_spread_matches_the_simulated_noise() -> None:
    truth = deformed_panel("bow", n=120, seed=3)
    ids = _ids(120, 30)
    rng = np.random.default_rng(5)
    sigma = np.array([0.005, 0.02, 0.008])
    runs = []
    for _ in range(8):
        rot = Rotation.from_euler("xyz", rng.normal(0, 0.01, 3), degrees=True).as_matrix()
        pts = (truth + rng.normal(0, 1, truth.shape) * sigma) @ rot.T + rng.normal(0, 1, 3)
        perm = np.concatenate([np.arange(30), 30 + rng.permutation(90)])
        runs.append(([ids[i] for i in range(120)], pts[perm]))
    rep = repeatability(runs)
    assert len(rep.target_ids) == 120
    # 8 runs, 120 targets: the RMS spread estimates sigma to a few per cent (alignment takes 6
    # of the 120 x 3 degrees of freedom).
    np.testing.assert_allclose(rep.coord_std_mm, sigma, rtol=0.08)
    with pytest.raises(InputError, match="at least 2 runs"):
        repeatability(runs[:1])


def test_fit_similarity_recovers_the_scale_and_a_rigid_fit_does_not() -> None:
    from ivmp_core.flatness.comparison import fit_rigid, fit_similarity

    rng = np.random.default_rng(3)
    src = rng.uniform(0, 700, (40, 3))
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    dst = 0.97 * src @ rot.T + [10.0, -5.0, 300.0]
    sim = fit_similarity(src, dst)
    assert sim.scale == pytest.approx(0.97, abs=1e-12) and sim.rmse_mm.max() < 1e-9
    np.testing.assert_allclose(sim.apply(src), dst, atol=1e-9)
    rigid = fit_rigid(src, dst)
    assert rigid.scale == 1.0 and rigid.rmse_mm.max() > 1.0
