import dataclasses

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.free_network import FreeNetworkParams, adjust_free_network
from ivmp_core.photogrammetry.network_selection import restrict_network
from ivmp_core.photogrammetry.network_start import check_connected, orient_network
from ivmp_core.simulation.target_network import TRUE_VALUES, simulate


def _similarity(a, b):
    ca, cb = a.mean(0), b.mean(0)
    u, sv, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.diag([1.0, 1.0, np.linalg.det(u @ vt)])
    rot = u @ d @ vt
    return rot, cb - rot @ ca  # rigid: scale comes from the bar


def _errors_and_sigmas(result, truth):
    rot, t = _similarity(result.points, truth)
    err = (rot @ result.points.T).T + t - truth
    cov = np.einsum("ij,pjk,lk->pil", rot, result.point_cov_mm2, rot)
    return err, np.sqrt(np.einsum("pii->pi", cov))


def test_synthetic_network_from_scratch_recovers_truth_with_honest_sigmas():
    data, cam, poses, pts = simulate(seed=1)
    start_cam = cam.with_values(TRUE_VALUES * np.r_[1.002, 0, 0, 0.8, 0.8, 0, 0, 0, 1, 1])
    start = orient_network(data, start_cam)
    assert start.left_out == ()
    sub, p0, x0, _ = restrict_network(data, start.poses, start.points)
    result = adjust_free_network(sub, start_cam, p0, x0)
    assert result.sigma0_mm == pytest.approx(0.0005, rel=0.06)
    assert (
        result.redundancy
        == 2 * len(sub.xy_mm) + 1 - (7 + 6 * len(sub.image_ids) + 3 * len(sub.point_ids)) + 6
    )
    err, sig = _errors_and_sigmas(result, pts[np.searchsorted(data.point_ids, sub.point_ids)])
    # honest sigmas: RMS error / RMS sigma per axis near 1 (not smaller than the error)
    ratio = np.sqrt((err**2).mean(0)) / np.sqrt((sig**2).mean(0))
    assert np.all(ratio < 1.5) and np.all(ratio > 0.5), ratio
    free = result.camera.free_indices()
    z = (result.camera.values[free] - TRUE_VALUES[free]) / np.sqrt(np.diag(result.interior_cov))
    assert np.all(np.abs(z) < 4.0), z
    assert result.distance_adjusted_mm[0] == pytest.approx(sub.distance_mm[0], abs=0.03)


def test_gross_error_is_found_by_the_standardised_residual():
    data, cam, poses, pts = simulate(seed=2, n_images=16, grid=6)
    xy = data.xy_mm.copy()
    xy[40] += [0.01, 0.0]  # 20 sigma
    bad = dataclasses.replace(data, xy_mm=xy)
    rng = np.random.default_rng(0)
    result = adjust_free_network(
        bad,
        cam,
        poses + rng.normal(0, [1, 1, 1, 1e-3, 1e-3, 1e-3], poses.shape),
        pts + rng.normal(0, 1, pts.shape),
    )
    image, point = (
        int(data.image_ids[data.image_index[40]]),
        int(data.point_ids[data.point_index[40]]),
    )
    assert result.outliers == ((image, point),)
    assert not result.used[40] and result.used.sum() == len(xy) - 1
    assert result.sigma0_mm == pytest.approx(0.0005, rel=0.1)


def test_full_covariance_agrees_with_blocks_and_inner_constraint_holds():
    data, cam, poses, pts = simulate(seed=4, n_images=12, grid=5)
    result = adjust_free_network(data, cam, poses, pts, FreeNetworkParams())
    full = result.point_cov_full_mm2
    p = len(pts)
    blocks = np.stack([full[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(p)])
    np.testing.assert_allclose(blocks, result.point_cov_mm2, rtol=1e-6, atol=1e-14)
    # the datum: no translation of the points' covariance (sum over points of the blocks' rows)
    g = np.tile(np.eye(3), (p, 1))
    assert np.abs(g.T @ full @ g).max() < 1e-9 * np.abs(full).max()


def test_disconnected_network_names_the_groups():
    data, cam, poses, pts = simulate(seed=5, n_images=8, grid=5)
    # images 1-4 keep points 0-11, images 5-8 keep points 13-24: no shared point
    keep = np.where(data.image_index < 4, data.point_index < 12, data.point_index > 12)
    cut = dataclasses.replace(
        data,
        image_index=data.image_index[keep],
        point_index=data.point_index[keep],
        xy_mm=data.xy_mm[keep],
    )
    with pytest.raises(InputError, match=r"net\.phc: network is disconnected into 2 groups"):
        check_connected(cut, "net.phc", 5)


def test_without_full_covariance_blocks_agree_and_the_test_uses_mean_redundancy():
    data, cam, poses, pts = simulate(seed=4, n_images=12, grid=5)
    full = adjust_free_network(data, cam, poses, pts)
    blocks = adjust_free_network(
        data, cam, poses, pts, FreeNetworkParams(full_covariance_max_unknowns=0)
    )
    assert blocks.point_cov_full_mm2 is None
    np.testing.assert_allclose(blocks.point_cov_mm2, full.point_cov_mm2, rtol=1e-6, atol=1e-14)
    mean_r = full.redundancy / (2 * len(data.xy_mm) + 1)
    np.testing.assert_allclose(blocks.redundancy_number, mean_r)
    assert np.mean(full.redundancy_number) == pytest.approx(mean_r, rel=0.01)


def test_image_that_cannot_be_oriented_is_listed_with_why():
    data, cam, poses, pts = simulate(seed=6, n_images=10, grid=5)
    # a new image sharing 5 new points with image 1 only: connected, but nothing to resect on
    first = np.flatnonzero(data.image_index == 0)[:5]
    other = np.flatnonzero(data.image_index == 1)[:5]
    new_pt = len(data.point_ids) + np.arange(5)
    new_img = len(data.image_ids)
    extended = dataclasses.replace(
        data,
        image_ids=np.r_[data.image_ids, 99],
        point_ids=np.r_[data.point_ids, 901 + np.arange(5)],
        image_index=np.r_[data.image_index, np.zeros(5, int), np.full(5, new_img)],
        point_index=np.r_[data.point_index, new_pt, new_pt],
        xy_mm=np.r_[data.xy_mm, data.xy_mm[first], data.xy_mm[other]],
    )
    check_connected(extended, "net.phc", 5)
    start = orient_network(extended, cam)
    assert start.left_out == (
        (99, "only 0 of its points could be triangulated (5 needed for a resection)"),
    )
    sub, p0, x0, _ = restrict_network(extended, start.poses, start.points)
    assert 99 not in sub.image_ids and not np.isin(901 + np.arange(5), sub.point_ids).any()
    assert adjust_free_network(sub, cam, p0, x0).sigma0_mm == pytest.approx(0.0005, rel=0.15)
