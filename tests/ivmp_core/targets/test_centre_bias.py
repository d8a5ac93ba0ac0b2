"""Perspective centre bias: exact against a dense projected rim, IVMP's numbers, correction."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.targets.centre_bias import (
    blur_corrected_axes_px,
    centre_bias_px,
    correct_centre_bias,
    distorted_images_px,
    ellipse_axes_px,
    ellipse_centres_px,
    projected_centres_px,
)

FOCAL_PX = 24.0 / 0.0055  # IVMP: 24 mm lens, 5.5 um pixels
K = np.array([[FOCAL_PX, 0.0, 3287.5], [0.0, FOCAL_PX, 2191.5], [0.0, 0.0, 1.0]])


def _tilted(tilt_deg: float) -> np.ndarray:
    t = math.radians(tilt_deg)
    return np.array([[math.sin(t), 0.0, -math.cos(t)]])


def _rim_ellipse(centre, normal, radius):
    """Centre and semi-axes of the ellipse through 2000 projected rim points (independent)."""
    n = normal / np.linalg.norm(normal)
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    t = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    rim = centre + radius * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    uv = projected_centres_px(K, rim)
    (cu, cv), (w, h), _ = cv2.fitEllipse(uv.astype(np.float32))
    return np.array([cu, cv]), sorted([w / 2, h / 2], reverse=True)


@pytest.mark.parametrize(
    ("centre", "tilt"), [((0, 0, 2500.0), 45.0), ((900.0, -600.0, 2500.0), 60.0)]
)
def test_ellipse_centre_matches_the_projected_rim(centre, tilt):
    c = np.array([centre], dtype=float)
    ref_centre, ref_axes = _rim_ellipse(c[0], _tilted(tilt)[0], 10.0)
    assert np.allclose(ellipse_centres_px(K, c, _tilted(tilt), 10.0)[0], ref_centre, atol=2e-3)
    assert np.allclose(ellipse_axes_px(K, c, _tilted(tilt), 10.0)[0], ref_axes, atol=2e-3)


def test_no_bias_for_a_target_facing_the_camera():
    c = np.array([[700.0, 300.0, 2500.0]])
    assert np.abs(centre_bias_px(K, c, [[0, 0, -1.0]], 10.0)).max() < 1e-9


def test_ivmp_geometry_numbers():
    """2.5 m standoff, 45 deg tilt, on the optical axis: 10 mm and 20 mm diameter targets."""
    c = np.array([[0.0, 0.0, 2500.0]])
    small = np.linalg.norm(centre_bias_px(K, c, _tilted(45), 5.0))
    large = np.linalg.norm(centre_bias_px(K, c, _tilted(45), 10.0))
    assert small == pytest.approx(0.0087, abs=3e-4)
    assert large == pytest.approx(0.0349, abs=5e-4)
    # First-order model f (R / D)^2 sin(2 tilt) / 2.
    assert large == pytest.approx(FOCAL_PX * (10.0 / 2500.0) ** 2 / 2, rel=0.02)


def test_correction_returns_the_projected_centre():
    rng = np.random.default_rng(3)
    centres = np.column_stack(
        [rng.uniform(-1500, 1500, 20), rng.uniform(-900, 900, 20), rng.uniform(2000, 3500, 20)]
    )
    normals = np.column_stack(
        [rng.uniform(-0.8, 0.8, 20), rng.uniform(-0.5, 0.5, 20), -np.ones(20)]
    )
    radii = rng.uniform(5, 10, 20)
    measured = ellipse_centres_px(K, centres, normals, radii)
    corrected = correct_centre_bias(measured, K, centres, normals, radii)
    assert np.abs(corrected - projected_centres_px(K, centres)).max() < 1e-9
    # Normals wrong by ~3 deg leave a few thousandths of a pixel.
    tilted = normals + rng.normal(0, 0.05, normals.shape)
    approx = correct_centre_bias(measured, K, centres, tilted, radii)
    bias = np.linalg.norm(measured - projected_centres_px(K, centres), axis=1)
    left = np.linalg.norm(approx - projected_centres_px(K, centres), axis=1)
    assert left.max() < 0.005 and left.mean() < 0.25 * bias.mean()


def test_bad_input_raises():
    with pytest.raises(InputError):
        centre_bias_px(np.eye(2), [[0, 0, 1000.0]], [[0, 0, -1.0]], 5.0)
    with pytest.raises(InputError):
        centre_bias_px(K, [[0, 0, -1000.0]], [[0, 0, -1.0]], 5.0)
    with pytest.raises(InputError):
        centre_bias_px(K, [[0, 0, 1000.0]], [[0, 0, 0.0]], 5.0)
    with pytest.raises(InputError):
        correct_centre_bias(np.zeros((2, 2)), K, [[0, 0, 1000.0]], [[0, 0, -1.0]], 5.0)


def test_distorted_centroid_matches_the_renderers_truth_and_grows_with_size() -> None:
    """With the lens's distortion the bias is the distorted image's area centroid: equal to the
    renderer's own (independent, 512-vertex) `uc_px` truth, and the part distortion adds
    grows with the square of the target's size (a 28 mm dot vs an 11 mm one)."""
    from ivmp_core.geometry.camera_model import default_rig, project
    from ivmp_core.simulation.render import ellipse_truth
    from ivmp_core.simulation.scene import SceneParams, TargetParams, build_scene

    rig = default_rig()
    cam = rig.intrinsics("main")
    world_from_cam = np.eye(4)
    world_from_cam[:3, 3] = [5000.0, -2500.0, 1250.0]
    world_from_cam[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    cam_from_world = np.linalg.inv(world_from_cam)
    extra = []
    for diameter in (11.0, 28.0):
        scene = build_scene(SceneParams(targets=TargetParams(diameter_mm=diameter)))
        truth = ellipse_truth(scene, cam, cam_from_world)
        idx = [list(scene.target_id).index(t) for t in truth["target_id"]]
        c = scene.centre_mm[idx] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        n = scene.normal[idx] @ cam_from_world[:3, :3].T
        bias = centre_bias_px(cam.matrix, c, n, scene.radius_mm[idx], cam.dist)
        uv, _ = project(scene.centre_mm[idx], cam_from_world, cam)
        got = uv + bias
        want = truth[["uc_px", "vc_px"]].to_numpy()
        assert len(want) > 50
        assert np.abs(got - want).max() < 2e-4
        pinhole = centre_bias_px(cam.matrix, c, n, scene.radius_mm[idx])
        extra.append(np.median(np.linalg.norm(bias - pinhole, axis=1)))
    assert extra[1] > 4.0 * extra[0]  # (28 / 11)^2 = 6.5, less the first-order part


def test_distorted_axes_are_the_pinhole_ones_without_distortion_and_shrink_off_centre() -> None:
    """Without distortion the moment-equivalent axes of the rim polygon are the exact conic's
    (`ellipse_axes_px`); with the quick lens's barrel distortion a dot far off-centre images
    smaller, by the lens's local derivative (radially 1 + 3 k1 r^2, tangentially 1 + k1 r^2),
    which a 4096-vertex rim confirms."""
    k = np.array([[1091.0, 0.0, 821.5], [0.0, 1091.0, 547.5], [0.0, 0.0, 1.0]])
    dist = (-0.045, 0.012, 0.0, 0.0, 0.0)
    centres = np.array([[0.0, 0.0, 2500.0], [1000.0, 0.0, 2500.0], [900.0, 600.0, 2600.0]])
    normals = np.array([[0.0, 0.5, -1.0], [0.0, 0.0, -1.0], [0.3, 0.2, -1.0]])
    pinhole = ellipse_axes_px(k, centres, normals, 12.0)
    flat = distorted_images_px(k, np.zeros(5), centres, normals, 12.0)[1]
    assert np.allclose(flat, pinhole, rtol=1e-6)
    got = distorted_images_px(k, dist, centres, normals, 12.0)[1]
    fine = distorted_images_px(k, dist, centres, normals, 12.0, n_vertices=4096)[1]
    assert np.allclose(got, fine, rtol=2e-5)
    assert got[0] == pytest.approx(pinhole[0], rel=1e-5)  # on the axis: no change
    # The facing dot 1000 mm off-axis (r^2 = 0.16): its radial axis (u) shrinks by
    # 1 + 3 k1 r^2 (+ 5 k2 r^4) and its tangential one by 1 + k1 r^2 (+ k2 r^4).
    r2 = 0.16
    radial, tangential = (
        1 + 3 * dist[0] * r2 + 5 * dist[1] * r2**2,
        1 + dist[0] * r2 + dist[1] * r2**2,
    )
    assert got[1, 1] / pinhole[1, 1] == pytest.approx(radial, abs=2e-3)
    assert got[1, 0] / pinhole[1, 0] == pytest.approx(tangential, abs=2e-3)


def test_blur_corrected_axes_recover_a_blurred_dots_outline() -> None:
    """Extraction's ellipse fit on blurred, foreshortened dots measures them short along the
    major axis (2-9 % here); the curvature correction from its own edge width brings the major
    axis of every dot of 4 px semi-minor or more within 1 % of its outline (the minor within
    1.5 %), and improves every smaller one."""
    from scipy.spatial import cKDTree
    from target_scenes import SceneTarget, camera_matrix, render_scene

    from ivmp_core.targets.detection import ExtractionParams, detect_targets

    targets = []
    for i, radius in enumerate([2.0, 2.5, 3.0, 4.0, 6.0]):
        for j, tilt in enumerate([0.0, 35.0, 50.0]):
            a = math.radians(tilt)
            centre = np.array([-90.0 + 45.0 * i, -40.0 + 40.0 * j, 2500.0])
            targets.append(SceneTarget(centre, np.array([0.0, math.sin(a), -math.cos(a)]), radius))
    img, truth = render_scene(600, 400, targets, blur_sigma_px=1.0, noise_sigma=1.0)
    found = detect_targets(img, ExtractionParams())
    dist, k = cKDTree(found[["u_px", "v_px"]].to_numpy()).query(truth["ellipse_uv_px"])
    ok = dist < 1.0
    assert ok.sum() >= 13
    m = found.iloc[k[ok]]
    true = ellipse_axes_px(
        camera_matrix(600, 400),
        np.array([t.centre_cam_mm for t in targets]),
        np.array([t.normal_cam for t in targets]),
        np.array([t.radius_mm for t in targets]),
    )[ok]
    raw = m[["semi_major_px", "semi_minor_px"]].to_numpy() / true
    fixed = (
        blur_corrected_axes_px(
            m["semi_major_px"].to_numpy(),
            m["semi_minor_px"].to_numpy(),
            m["edge_width_px"].to_numpy(),
        )
        / true
    )
    big = true[:, 1] >= 4.0
    assert np.median(raw[big, 0]) < 0.985  # the bias exists
    assert np.abs(fixed[big, 0] - 1.0).max() < 0.01  # the major axis: what the radius uses
    assert np.abs(fixed[big, 1] - 1.0).max() < 0.015
    assert (np.abs(fixed[~big, 0] - 1.0) < np.abs(raw[~big, 0] - 1.0)).all()
    # No usable edge width: the axes come back unchanged.
    same = blur_corrected_axes_px(
        np.array([4.0, 5.0]), np.array([3.0, 4.0]), np.array([np.nan, 0.0])
    )
    assert np.array_equal(same, [[4.0, 3.0], [5.0, 4.0]])
