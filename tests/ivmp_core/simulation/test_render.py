"""Renderer truth: centroids, ellipse centres, code rings, radiometry, noise, blur.

Non-slow tests use the quick (4 x 4 binned) camera with 40 mm targets, which image about as
large as the paper's 12 mm targets do at full resolution.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest
from scipy.ndimage import map_coordinates

from ivmp_core.geometry.camera_model import default_rig, pixels_to_normalized, project
from ivmp_core.geometry.kinematics import PlatformMount, invert
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose
from ivmp_core.simulation.imaging import RenderParams, retro_gain, vignette
from ivmp_core.simulation.raster import TargetShape, _half_plane_fraction, target_coverage
from ivmp_core.simulation.render import render_rig, render_view
from ivmp_core.simulation.scene import SceneParams, TargetParams, build_scene
from ivmp_core.targets.centre_bias import ellipse_centres_px
from ivmp_core.targets.codes import decode_word, word_from_sectors

DARK = dict(panel_e=0.0, floor_e=0.0, far_e=0.0, mask_e=0.0, bar_e=0.0, black_level_dn8=0.0)


def _pose(plan, i):
    r = plan.stations.iloc[i]
    return planned_pose(r, PlatformMount())


@pytest.fixture(scope="module")
def big():
    scene = build_scene(SceneParams(targets=TargetParams(diameter_mm=40.0)))
    plan = plan_stations(scene, default_rig(), PlanParams())
    return scene, plan, default_rig("quick")


def _centroid(image, row, cap):
    """Intensity-weighted centroid inside the dot's ellipse grown by 1.5 px (at most ``cap``x)."""
    a = min(row.major_px + 1.5, row.major_px * cap)
    b = min(row.minor_px + 1.5, row.minor_px * cap)
    x0, x1 = int(row.uc_px - a - 2), int(row.uc_px + a + 3)
    y0, y1 = int(row.vc_px - a - 2), int(row.vc_px + a + 3)
    vv, uu = np.mgrid[y0:y1, x0:x1]
    th = np.radians(row.angle_deg)
    du, dv = uu - row.uc_px, vv - row.vc_px
    p1, p2 = du * np.cos(th) + dv * np.sin(th), -du * np.sin(th) + dv * np.cos(th)
    w = ((p1 / a) ** 2 + (p2 / b) ** 2 <= 1.0) * image[y0:y1, x0:x1].astype(float)
    return (w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()


def test_centroid_matches_the_true_centre(big):
    scene, plan, rig = big
    params = RenderParams(retro_e=3000.0, **DARK).ideal()
    err_c, err_u = [], []
    for station in (1, 12):
        for res in render_rig(scene, rig, _pose(plan, station), params, seed=0).values():
            assert res.truth["signal_e"].max() < params.full_well_e  # no clipping
            for row in res.truth.itertuples():
                if not row.in_image or row.minor_px < 3.0:
                    continue
                cap = 1.9 if not pd.isna(row.code_id) else 3.0  # stay inside the code ring
                cu, cv = _centroid(res.image, row, cap)
                err_c.append(np.hypot(cu - row.uc_px, cv - row.vc_px))
                err_u.append(np.hypot(cu - row.u_px, cv - row.v_px))
    err_c, err_u = np.array(err_c), np.array(err_u)
    assert len(err_c) > 100
    # Exact area anti-aliasing: the centroid is the dot image's area centroid to < 0.01 px;
    # what is left is the pixel sampling of a finite dot, not the renderer.
    assert err_c.max() < 0.01
    assert np.sqrt(np.mean(err_c**2)) < 0.004
    # The image of the 3D centre is measurably elsewhere (perspective eccentricity).
    assert err_u.max() > 5 * err_c.max()


def test_ellipse_truth_agrees_with_an_independent_conic(big):
    scene, plan, rig = big
    camera = rig.main.model_copy(update={"dist": (0.0, 0.0, 0.0, 0.0, 0.0)})
    cam_from_world = invert(_pose(plan, 3))
    res = render_view(scene, camera, cam_from_world, RenderParams().ideal(), seed=0)
    ids = list(scene.target_id)
    idx = [ids.index(t) for t in res.truth["target_id"]]
    c = scene.centre_mm[idx] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    n = scene.normal[idx] @ cam_from_world[:3, :3].T
    theirs = ellipse_centres_px(camera.matrix, c, n, scene.radius_mm[idx])
    ours = res.truth[["ue_px", "ve_px"]].to_numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    # Without distortion the area centroid is the ellipse centre.
    np.testing.assert_allclose(res.truth[["uc_px", "vc_px"]].to_numpy(), ours, atol=2e-4)
    uv, _ = project(scene.centre_mm[idx], cam_from_world, camera)
    np.testing.assert_allclose(res.truth[["u_px", "v_px"]].to_numpy(), uv, atol=1e-9)


def _decode(image, row, n_bits, ring_mid_ratio):
    """Reference decoder: read the ring along the dot's ellipse scaled to mid-ring radius.

    The target faces the camera, so going counterclockwise on its face is going clockwise
    in (u, v); under the local affine map equal face angles are equal ellipse parameters.
    """
    per = 8
    psi = (np.arange(n_bits * per) + 0.5) * 2 * np.pi / (n_bits * per)
    th = np.radians(row.angle_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    local = np.stack([row.major_px * np.cos(psi), -row.minor_px * np.sin(psi)]) * ring_mid_ratio
    pts = rot @ local + np.array([[row.ue_px], [row.ve_px]])
    vals = map_coordinates(image.astype(float), [pts[1], pts[0]], order=1)
    bits = vals > 0.5 * (vals.max() + vals.min())
    best = max(
        range(per),
        key=lambda o: np.sum(
            np.all(
                np.roll(bits, -o).reshape(n_bits, per)[:, 1:-1]
                == np.roll(bits, -o).reshape(n_bits, per)[:, [1]],
                axis=1,
            )
        ),
    )
    sectors = np.roll(bits, -best).reshape(n_bits, per)[:, per // 2]
    return decode_word(word_from_sectors(sectors), n_bits)


@pytest.mark.parametrize("realistic", [False, True], ids=["ideal", "noise+blur"])
def test_code_rings_decode_to_their_ids(big, realistic):
    scene, plan, rig = big
    params = RenderParams() if realistic else RenderParams(**DARK).ideal()
    decoded = 0
    for station in (1, 12):
        for res in render_rig(scene, rig, _pose(plan, station), params, seed=3).values():
            coded = res.truth[res.truth["code_id"].notna() & res.truth["in_image"]]
            for row in coded.itertuples():
                if row.minor_px * 2.5 * 2 * np.pi / scene.n_bits < 2.0:  # sector < 2 px wide
                    continue
                assert (
                    _decode(res.image, row, scene.n_bits, scene.ring.mid_radius_ratio)
                    == row.code_id
                )
                decoded += 1
    assert decoded >= 20


def test_noise_matches_shot_plus_read(big):
    scene, plan, rig = big
    pose = invert(_pose(plan, 12))
    base = RenderParams(bit_depth=16, texture_contrast=0.0, f_number=None, read_noise_e=12.0)
    clean = render_view(
        scene, rig.main, pose, base.model_copy(update={"noise": False}), 0
    ).image.astype(float)
    a = render_view(scene, rig.main, pose, base, 1).image.astype(float)
    b = render_view(scene, rig.main, pose, base, 2).image.astype(float)
    again = render_view(scene, rig.main, pose, base, 1).image
    np.testing.assert_array_equal(again, a)
    patch = (slice(500, 700), slice(100, 300))
    gain = 65535.0 / base.full_well_e
    signal_e = (clean[patch] - base.black_level_dn8 * 257.0) / gain
    expected = np.sqrt(signal_e + base.read_noise_e**2) * gain
    measured = (a[patch] - b[patch]) / np.sqrt(2.0)
    assert np.std(measured) == pytest.approx(np.sqrt(np.mean(expected**2)), rel=0.05)
    assert abs(np.mean(a[patch] - clean[patch])) < 4.0 * np.std(measured) / np.sqrt(measured.size)


def test_radiometry_in_the_truth(big):
    scene, plan, rig = big
    params = RenderParams()
    res = render_view(scene, rig.main, invert(_pose(plan, 1)), params, 0)
    t = res.truth
    cos_i = np.cos(np.radians(t["incidence_deg"].to_numpy()))
    ids = list(scene.target_id)
    c = np.array([scene.centre_mm[ids.index(i)] for i in t["target_id"]])
    pc = c @ res.cam_from_world[:3, :3].T + res.cam_from_world[:3, 3]
    expected = (
        params.retro_e
        * retro_gain(cos_i, params)
        * (params.reference_range_mm / t["range_mm"]) ** 2
    )
    expected *= vignette(pc[:, :2] / pc[:, 2:3], params)
    np.testing.assert_allclose(t["signal_e"], expected, rtol=1e-9)
    g = retro_gain(np.cos(np.radians([0.0, 30.0, 60.0, 79.0, 85.0])), params)
    assert np.all(np.diff(g) < 0) and g[0] == 1.0 and g[-1] == 0.0


def test_blur_spreads_but_keeps_the_flux(big):
    scene, plan, rig = big
    pose = invert(_pose(plan, 12))
    sharp = RenderParams(retro_e=3000.0, **DARK).ideal()  # unsaturated, so flux is comparable
    blurred = sharp.model_copy(update={"f_number": 4.0, "focus_mm": 1500.0, "motion_blur_px": 4.0})
    a = render_view(scene, rig.main, pose, sharp, 0)
    b = render_view(scene, rig.main, pose, blurred, 0)
    row = a.truth[a.truth["in_image"] & a.truth["code_id"].isna()].sort_values("minor_px").iloc[-1]
    r = int(3 * row.major_px) + 10
    h, w = a.image.shape
    y0, y1 = max(int(row.vc_px) - r, 0), min(int(row.vc_px) + r, h)
    x0, x1 = max(int(row.uc_px) - r, 0), min(int(row.uc_px) + r, w)
    win = (slice(y0, y1), slice(x0, x1))
    fa, fb = a.image[win].astype(float), b.image[win].astype(float)
    assert fb.sum() == pytest.approx(fa.sum(), rel=0.01)
    vv, uu = np.mgrid[y0:y1, x0:x1]

    def spread(img, coord):
        m = (img * coord).sum() / img.sum()
        return (img * (coord - m) ** 2).sum() / img.sum()

    # Defocus widens the blob both ways; motion along +u (angle 0) adds L^2 / 12 in u only.
    grow_u, grow_v = spread(fb, uu) - spread(fa, uu), spread(fb, vv) - spread(fa, vv)
    assert grow_v > 0.1
    assert grow_u - grow_v == pytest.approx(4.0**2 / 12.0, rel=0.25)


def test_vignetting_and_bit_depth(big):
    scene, plan, rig = big
    pose = invert(_pose(plan, 12))
    flat = RenderParams(
        noise=False,
        f_number=None,
        texture_contrast=0.0,
        black_level_dn8=0.0,
        bit_depth=16,
        background_binning=1,
    )
    on = render_view(scene, rig.main, pose, flat, 0).image.astype(float)
    off = render_view(
        scene, rig.main, pose, flat.model_copy(update={"vignetting": 0.0}), 0
    ).image.astype(float)
    cam = rig.main
    for u, v in ((200, 200), (820, 540), (1500, 950)):
        x, y = pixels_to_normalized(np.array([[u, v]], float), cam)[0]  # true field angle
        assert on[v, u] / off[v, u] == pytest.approx(1.0 / (1.0 + x * x + y * y) ** 2, rel=0.02)
    img8 = render_view(scene, rig.main, pose, RenderParams(), 0).image
    assert img8.dtype == np.uint8 and img8.shape == (1096, 1644)
    hot = render_view(scene, rig.main, pose, RenderParams(retro_e=1e6), 0).image
    assert hot.max() == 255


def test_nothing_behind_the_camera(big):
    scene, plan, rig = big
    pose = _pose(plan, 12)
    away = pose @ np.diag([-1.0, 1.0, -1.0, 1.0])  # turned 180 deg about the image's y axis
    res = render_view(scene, rig.main, invert(away), RenderParams(), 0)
    assert len(res.truth) == 0
    np.testing.assert_array_equal(res.cam_from_world, invert(away))


def test_scale_bar_is_drawn(big):
    scene, plan, rig = big
    params = RenderParams(bar_e=50.0, panel_e=2000.0, texture_contrast=0.0).ideal()
    for station in range(len(plan.stations)):
        res = render_view(scene, rig.main, invert(_pose(plan, station)), params, 0)
        uv, _ = project(scene.bars[0].face_mm.mean(axis=0)[None], res.cam_from_world, rig.main)
        u, v = np.round(uv[0]).astype(int)
        if 20 <= u < 1624 and 20 <= v < 1076:
            panel = res.image[v - 15 : v + 16, u - 15 : u + 16].astype(float)
            assert res.image[v, u] < 0.5 * np.percentile(panel, 90)
            return
    pytest.fail("bar 1 not seen by any main camera")


@pytest.mark.slow
def test_full_resolution_render():
    scene = build_scene(SceneParams())
    rig = default_rig()
    plan = plan_stations(scene, rig, PlanParams())
    pose = invert(_pose(plan, 11))
    t0 = time.process_time()
    res = render_view(scene, rig.main, pose, RenderParams(), 0)
    cpu = time.process_time() - t0
    assert res.image.shape == (4384, 6576)
    assert cpu < 3.0  # the bench measures the <= 1 s target on an idle core
    ideal = render_view(scene, rig.main, pose, RenderParams(retro_e=2000.0, **DARK).ideal(), 0)
    errs = [
        np.hypot(
            *(
                np.array(_centroid(ideal.image, row, 1.9 if not pd.isna(row.code_id) else 3.0))
                - [row.uc_px, row.vc_px]
            )
        )
        for row in ideal.truth.itertuples()
        if row.in_image and row.minor_px >= 3.0
    ]
    assert len(errs) > 30 and max(errs) < 0.01


def test_half_plane_fraction_is_exact():
    rng = np.random.default_rng(5)
    ang = rng.uniform(0, 2 * np.pi, 200)
    dist = rng.uniform(-0.8, 0.8, 200)
    nx, ny = np.cos(ang), np.sin(ang)
    ours = _half_plane_fraction(dist, nx, ny)
    s = (np.arange(400) + 0.5) / 400 - 0.5
    gx, gy = np.meshgrid(s, s)
    brute = np.array([np.mean(nx[k] * gx + ny[k] * gy <= dist[k]) for k in range(200)])
    np.testing.assert_allclose(ours, brute, atol=3e-3)
    assert _half_plane_fraction(np.array([0.0]), np.array([1.0]), np.array([0.0]))[0] == 0.5


@pytest.mark.parametrize(
    ("radius_px", "rel", "centre_px"), [(1.3, 5e-3, 0.03), (2.7, 1e-3, 0.01), (6.2, 5e-4, 0.005)]
)
def test_coverage_area_of_a_face_on_disc(radius_px, rel, centre_px):
    """Areas are exact to `rel`; centroids carry only the pixel-sampling bias of a small disc."""
    # Face plane = image plane at 1 mm per px: the homography is a pure scaling + shift.
    h, w = 40, 40
    u0, v0 = 20.37, 19.81
    uu, vv = np.meshgrid(np.arange(w + 1) - 0.5, np.arange(h + 1) - 0.5)
    corners = np.stack([uu, vv], axis=-1)
    face_from_norm = np.array([[1.0, 0.0, -u0], [0.0, 1.0, -v0], [0.0, 0.0, 1.0]])
    shape = TargetShape(radius_mm=radius_px, mask_radius_mm=radius_px * 1.8)
    retro, sticker = target_coverage(corners, face_from_norm, shape, supersample=8)
    assert retro.sum() == pytest.approx(np.pi * radius_px**2, rel=rel)
    assert sticker.sum() == pytest.approx(np.pi * (1.8 * radius_px) ** 2, rel=rel)
    yy, xx = np.mgrid[0:h, 0:w]
    assert (retro * xx).sum() / retro.sum() == pytest.approx(u0, abs=centre_px)
    assert (retro * yy).sum() / retro.sum() == pytest.approx(v0, abs=centre_px)
