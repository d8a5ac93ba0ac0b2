"""Target extraction: accuracy on rendered truth, false-target filters, real images, bad input.

Synthetic images come from the analytic generator in ``target_scenes.py`` (exact projected
circles, supersampled) and, at reduced size, from the scene renderer ``ivmp_core.simulation.render``.
Real-data tests skip when ../shared/data is absent.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree
from target_scenes import SceneTarget, panel_targets, paper_texture, render_scene

from ivmp_core.errors import InputError
from ivmp_core.targets.detection import (
    COLUMNS,
    ExtractionParams,
    detect_targets,
    extract_targets,
)
from ivmp_core.targets.grey_image import grey_for_extraction, validate_grey_image
from tasks.sources.image_files import read_image

DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data not found at {DATA}")


def _match(df: pd.DataFrame, uv: np.ndarray, tol: float = 2.0):
    if len(df) == 0:
        return np.zeros(len(uv), bool), np.zeros(len(uv), int)
    d, idx = cKDTree(df[["u_px", "v_px"]].to_numpy()).query(uv)
    return d < tol, idx


def _score(df: pd.DataFrame, truth: dict):
    ok, idx = _match(df, truth["uv_px"])
    want = truth["detectable"]
    found = ok & want
    det = df.iloc[idx[found]]
    err = det[["u_px", "v_px"]].to_numpy() - truth["ellipse_uv_px"][found]
    got = det.code_id.to_numpy(dtype=float, na_value=0)
    return {
        "found": found.sum() / want.sum(),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "ratio": float(np.sqrt(np.mean(err**2 / det.sigma_px.to_numpy()[:, None] ** 2))),
        "wrong": int(((got > 0) & (got != truth["code_id"][found])).sum()),
        "decoded": int(((got > 0) & (got == truth["code_id"][found])).sum()),
        "coded": int((truth["code_id"][found] > 0).sum()),
        "extra": int(len(df) - len(set(idx[ok]))),
    }


@pytest.fixture(scope="module")
def scenes():
    out = []
    for seed in range(3):
        targets = panel_targets(1600, 1200, seed=seed)
        out.append(render_scene(1600, 1200, targets, seed=seed))
    return out


def test_columns_and_dtypes(scenes):
    df = detect_targets(scenes[0][0])
    assert list(df.columns) == list(COLUMNS)
    assert {c: str(t) for c, t in df.dtypes.items()} == COLUMNS
    assert df.angle_deg.between(0, 180).all()
    assert (df.semi_major_px >= df.semi_minor_px).all()
    assert df.quality.between(0, 1).all() and (df.sigma_px > 0).all()


def test_accuracy_on_analytic_scenes(scenes):
    stats = [_score(detect_targets(img), truth) for img, truth in scenes]
    found = np.mean([s["found"] for s in stats])
    rmse = np.sqrt(np.mean([s["rmse"] ** 2 for s in stats]))
    ratio = np.sqrt(np.mean([s["ratio"] ** 2 for s in stats]))
    assert found >= 0.995
    assert rmse <= 0.02
    assert 0.67 <= ratio <= 1.5
    assert sum(s["wrong"] for s in stats) == 0
    assert sum(s["decoded"] for s in stats) >= 0.95 * sum(s["coded"] for s in stats)
    # Code-ring segments are never reported: no detection without a truth target nearby.
    assert sum(s["extra"] for s in stats) <= 3  # dots of targets cut by the border only


def test_sixteen_bit_and_dark_on_light():
    targets = panel_targets(1000, 800, seed=5, coded_fraction=0.5)
    img16, truth = render_scene(
        1000, 800, targets, background=3000, foreground=52000, noise_sigma=300, dtype=np.uint16
    )
    s16 = _score(detect_targets(img16), truth)
    assert s16["found"] >= 0.99 and s16["rmse"] <= 0.02 and s16["wrong"] == 0
    dark, truth = render_scene(1000, 800, targets, background=230, foreground=30, seed=2)
    df = detect_targets(dark)
    sd = _score(df, truth)
    assert sd["found"] >= 0.99 and sd["rmse"] <= 0.02 and sd["wrong"] == 0
    assert set(df.polarity) == {"dark"}
    light = detect_targets(dark, ExtractionParams(polarity="light"))
    assert len(light) == 0


def _single(target: SceneTarget, **kw):
    return render_scene(400, 300, [target], **kw)


def _facing(u_mm: float = 0.0, v_mm: float = 0.0, radius_mm: float = 8.0, **kw) -> SceneTarget:
    return SceneTarget(np.array([u_mm, v_mm, 2500.0]), np.array([0.0, 0.0, -1.0]), radius_mm, **kw)


def test_target_cut_by_the_border_is_not_reported():
    # 400 px wide image, 4364 px focal length: the image edge is 114.6 mm off-axis at 2.5 m;
    # an 8 mm radius dot centred 110 mm off-axis sticks out by 3.4 mm (6 px).
    img, truth = _single(_facing(u_mm=110.0))
    assert not truth["visible"][0]
    assert len(detect_targets(img)) == 0
    img, _ = _single(_facing(u_mm=90.0))
    assert len(detect_targets(img)) == 1


def test_merged_blobs_and_streaks_are_rejected():
    img = np.full((200, 300), 20, np.uint8)
    cv2.circle(img, (100, 100), 12, 220, -1, cv2.LINE_AA)
    cv2.circle(img, (118, 100), 12, 220, -1, cv2.LINE_AA)  # two overlapping dots
    cv2.ellipse(img, ((220, 100), (60, 8), 20), 220, -1, cv2.LINE_AA)  # 7.5:1 streak
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    assert len(detect_targets(img)) == 0


def test_low_contrast_and_glints_are_rejected():
    rng = np.random.default_rng(0)
    base = rng.normal(40, 3, (200, 300)).astype(np.float32)
    faint = base.copy()
    cv2.circle(faint, (150, 100), 10, 52, -1, cv2.LINE_AA)  # 12 levels = 4 noise sigma
    assert len(detect_targets(np.clip(faint, 0, 255).astype(np.uint8))) == 0
    glint = base.copy()
    yy, xx = np.mgrid[:200, :300]
    glint += 200 * np.exp(-((xx - 150) ** 2 + (yy - 100) ** 2) / (2 * 4.0**2))  # no plateau
    assert len(detect_targets(np.clip(glint, 0, 255).astype(np.uint8))) == 0
    good = base.copy()
    cv2.circle(good, (150, 100), 10, 220, -1, cv2.LINE_AA)
    assert len(detect_targets(np.clip(good, 0, 255).astype(np.uint8))) == 1


def test_hollow_dot_is_flagged_and_its_hole_not_reported():
    img = np.full((200, 300), 230, np.uint8)
    cv2.circle(img, (100, 100), 20, 25, -1, cv2.LINE_AA)
    cv2.circle(img, (100, 100), 6, 230, -1, cv2.LINE_AA)
    cv2.circle(img, (200, 100), 20, 25, -1, cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    df = detect_targets(img)
    assert len(df) == 2
    donut = df.loc[df.u_px < 150].iloc[0]
    assert donut.is_donut and not df.loc[df.u_px > 150].iloc[0].is_donut
    assert abs(donut.u_px - 100) < 0.05 and abs(donut.semi_major_px - 20.5) < 0.5


def test_twelve_bit_codes_and_code_bits_zero():
    targets = [
        _facing(-25 + 50 * i, 0.0, 5.0, code_id=cid, roll_deg=40.0 * i)
        for i, cid in enumerate((1, 77))
    ]
    img, truth = render_scene(600, 300, targets, n_bits=12)
    df = detect_targets(img, ExtractionParams(code_bits=12))
    assert sorted(df.code_id.dropna().tolist()) == [1, 77]
    assert len(df) == 2  # ring segments suppressed
    plain = detect_targets(img, ExtractionParams(code_bits=0))
    assert plain.code_id.isna().all() and len(plain) >= 2


def test_no_targets_gives_an_empty_table():
    rng = np.random.default_rng(0)
    df = detect_targets(rng.normal(100, 2, (300, 400)).clip(0, 255).astype(np.uint8))
    assert len(df) == 0 and list(df.columns) == list(COLUMNS)
    assert len(detect_targets(np.zeros((64, 64), np.uint8))) == 0


def test_bad_input_raises_input_error():
    for bad in (
        None,
        [[1, 2]],
        np.zeros((0, 10), np.uint8),
        np.zeros((50, 60, 3), np.int32),
        np.zeros((50, 50), np.int32),
        np.zeros((5, 5), np.uint8),
        np.full((20, 20), np.nan, np.float32),
    ):
        with pytest.raises(InputError):
            detect_targets(bad)  # type: ignore[arg-type]
    grey_as_rgb = np.repeat(np.arange(400, dtype=np.uint8).reshape(20, 20)[..., None], 3, axis=2)
    assert validate_grey_image(grey_as_rgb).shape == (20, 20)
    assert grey_for_extraction(grey_as_rgb)[1] == "none (identical colour channels)"


def test_colour_images_become_grey_by_luma_or_one_channel():
    rgb = np.zeros((10, 12, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 100, 50
    grey, how = grey_for_extraction(rgb)
    assert how == "luma BT.601 (0.299 R + 0.587 G + 0.114 B)"
    assert grey.shape == (10, 12) and (grey == round(0.299 * 200 + 0.587 * 100 + 0.114 * 50)).all()
    rgba16 = np.concatenate([rgb.astype(np.uint16) * 257, np.zeros((10, 12, 1), np.uint16)], 2)
    grey16, _ = grey_for_extraction(rgba16)
    assert (
        grey16.dtype == np.uint16
        and abs(int(grey16[0, 0]) - 0.299 * 51400 - 0.587 * 25700 - 0.114 * 12850) <= 1
    )
    for channel, value in (("red", 200), ("green", 100), ("blue", 50)):
        plane, how = grey_for_extraction(rgb, channel)
        assert how == f"{channel} channel" and (plane == value).all()

    # Targets only in the green channel: that channel gives exactly the grey result, luma the
    # same targets at 0.587 x the contrast, the flat red channel none.
    img, truth = render_scene(400, 300, [_facing(0.0, 0.0, 6.0)])
    scene = np.stack([np.full_like(img, 90), img, np.full_like(img, 30)], axis=2)
    grey_result = detect_targets(img)
    green = extract_targets(scene, ExtractionParams(channel="green"))
    pd.testing.assert_frame_equal(green.targets, grey_result)
    assert green.grey_conversion == "green channel" and len(grey_result) == 1
    luma = extract_targets(scene)
    assert luma.grey_conversion.startswith("luma") and len(luma.targets) == 1
    assert abs(luma.targets.u_px[0] - grey_result.u_px[0]) < 0.02
    assert abs(luma.targets.contrast[0] / grey_result.contrast[0] - 0.587) < 0.02
    assert len(detect_targets(scene, ExtractionParams(channel="red"))) == 0


@needs_data
def test_tu_dresden_sheet_decodes_every_id():
    # The colour JPEG as it is, default settings (luma, 14-bit codes).
    found = extract_targets(read_image(DATA / "coded_targets_tu_dresden" / "in.jpg"))
    assert found.grey_conversion.startswith("luma") and found.n_too_large == 0
    df = found.targets
    ids = set(df.code_id.dropna().astype(int))
    expected = {1, 3, 24, 43, 44, 49, 50, 70, 71, 91, 106, 107}
    assert expected <= ids
    # 92 is the noisy, blurred target right of 91, which the peer detector leaves undecoded;
    # its sectors read 1010111001 0000 (sheet order 91, 92), checked by eye against a render.
    assert ids - expected <= {92}
    assert df.code_id.notna().all()  # every target on the sheet is coded


@needs_data
@pytest.mark.parametrize(
    ("pair", "cam", "count"),
    [
        ("0001", 0, 80),
        ("0001", 1, 80),
        ("0002", 0, 80),
        ("0002", 1, 80),
        ("0003", 0, 81),
        ("0003", 1, 87),
    ],
)
def test_dot_plate_counts_and_donuts(pair, cam, count):
    # Default settings: ~96-106 px dots, larger than the first search pass (100 px), and
    # 14-bit code reading on; neither may cost a dot.
    path = DATA / "stereo_dots_dice" / f"CalB-sys2-{pair}_{cam}.jpeg"
    img = read_image(path)
    found = extract_targets(img)
    df = found.targets
    assert found.grey_conversion == "none" and found.n_too_large == 0
    assert df.code_id.isna().all()
    assert len(df) == count
    assert int(df.is_donut.sum()) == 3
    h, w = img.shape
    inside = (df.u_px - df.semi_major_px > 0) & (df.u_px + df.semi_major_px < w - 1)
    inside &= (df.v_px - df.semi_major_px > 0) & (df.v_px + df.semi_major_px < h - 1)
    assert inside.all()


@needs_data
def test_size_cap_rejects_with_a_count_and_code_reading_costs_no_dot():
    img = read_image(DATA / "stereo_dots_dice" / "CalB-sys2-0001_0.jpeg")
    full = detect_targets(img)
    plain = detect_targets(img, ExtractionParams(code_bits=0))
    pd.testing.assert_frame_equal(full, plain)
    capped = extract_targets(img, ExtractionParams(max_diameter_px=100))
    big = int((2 * full.semi_major_px > 100).sum())
    assert big > 0 and len(capped.targets) == len(full) - big
    assert capped.n_too_large >= big and capped.rejected["too large"] >= 1


@needs_data
def test_wall_and_floor_example_regression():
    path = DATA / "coded_targets_tu_dresden" / "test_data_example.jpg"
    df = detect_targets(read_image(path))  # colour JPEG, default settings
    # Checked by eye on an annotated render: 61 coded IDs in sheet runs (1-10, 15-23, 41-55,
    # 75-81 odd, 379-388, 398-410); 2 false uncoded detections (a light fleck on the floor,
    # a ring segment of a coded target cut by the right border).
    assert 255 <= len(df) <= 280
    ids = sorted(df.code_id.dropna().astype(int))
    assert len(ids) == len(set(ids)) and 58 <= len(ids) <= 62
    runs = [*range(1, 11), *range(15, 24), *range(41, 56), 75, 77, 79, 81]
    assert set(ids) <= {*runs, *range(379, 389), *range(398, 411)}


def test_against_the_scene_renderer():
    """The project's renderer (quick camera, 40 mm dots ~ 12 mm ones at full resolution)."""
    from ivmp_core.geometry.camera_model import default_rig
    from ivmp_core.geometry.kinematics import PlatformMount
    from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose
    from ivmp_core.simulation.imaging import RenderParams
    from ivmp_core.simulation.render import render_rig
    from ivmp_core.simulation.scene import SceneParams, TargetParams, build_scene

    scene = build_scene(SceneParams(targets=TargetParams(diameter_mm=40.0)))
    plan = plan_stations(scene, default_rig(), PlanParams())
    rig = default_rig("quick")
    params = ExtractionParams(code_bits=scene.n_bits)
    errs, sigmas, n_want, n_found, wrong, right, coded, extra = [], [], 0, 0, 0, 0, 0, 0
    for st in np.linspace(0, len(plan.stations) - 1, 4).astype(int):
        r = plan.stations.iloc[st]
        pose = planned_pose(r, PlatformMount())
        for res in render_rig(scene, rig, pose, RenderParams(), seed=int(st)).values():
            truth = res.truth
            df = detect_targets(res.image, params)
            ok, idx = _match(df, truth[["ue_px", "ve_px"]].to_numpy())
            # Fully visible and measurable: inside the frame, dot >= 6 px across.
            want = (truth.in_image & (2 * truth.minor_px >= 6)).to_numpy()
            hit = ok & want
            n_want += int(want.sum())
            n_found += int(hit.sum())
            extra += len(df) - len(set(idx[ok]))
            det = df.iloc[idx[hit]]
            errs.append(
                det[["u_px", "v_px"]].to_numpy() - truth[["ue_px", "ve_px"]].to_numpy()[hit]
            )
            sigmas.append(det.sigma_px.to_numpy())
            got = det.code_id.to_numpy(dtype=float, na_value=0)
            true_id = truth.code_id.to_numpy(dtype=float, na_value=0)[hit]
            wrong += int(((got > 0) & (got != true_id)).sum())
            right += int(((got > 0) & (got == true_id)).sum())
            coded += int((true_id > 0).sum())
    err, sig = np.concatenate(errs), np.concatenate(sigmas)
    assert n_want > 200
    assert n_found / n_want >= 0.995
    assert np.sqrt(np.mean(err**2)) <= 0.02
    assert 0.67 <= np.sqrt(np.mean(err**2 / sig[:, None] ** 2)) <= 1.5
    assert wrong == 0 and right >= 0.95 * coded
    assert extra == 0


def test_dim_targets_on_a_clean_background_and_none_on_paper_texture():
    """Below the full-scale contrast floor (14 of 255 levels, SNR ~45) on a uniform
    background: found, as marginal; the same dots on paper-like texture and the texture
    alone give no target."""
    targets = panel_targets(1200, 900, radius_mm=(2.6, 3.4), coded_fraction=0.0, seed=3)
    img, truth = render_scene(
        1200, 900, targets, background=20, foreground=34, noise_sigma=0.3, seed=3
    )
    df = detect_targets(img)
    s = _score(df, truth)
    assert s["found"] >= 0.99 and s["rmse"] <= 0.03 and 0.67 <= s["ratio"] <= 1.5
    assert s["extra"] == 0 and df.marginal.all()
    texture = paper_texture(img.shape, seed=1)
    textured = np.clip(img + texture, 0, 255).astype(np.uint8)
    assert len(detect_targets(textured)) == 0  # dim bumps on texture are not trusted
    assert len(detect_targets(np.clip(160 + 2 * texture, 0, 255).astype(np.uint8))) == 0


def test_small_dim_targets_at_full_resolution():
    """Default scene at full resolution (12 mm dots, 60-72 deg incidence at the far end): the
    dim 4-6 px dots below the full-scale contrast floor, whose background samples sit in their
    own blur, are found (122 of 124 in these 4 views when written; 85 % before the blur spill
    was taken out of the background test), code-ring segments of small coded targets are not
    reported."""
    from ivmp_core.geometry.camera_model import default_rig
    from ivmp_core.geometry.kinematics import PlatformMount
    from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose
    from ivmp_core.simulation.imaging import RenderParams
    from ivmp_core.simulation.render import render_rig
    from ivmp_core.simulation.scene import SceneParams, build_scene

    scene = build_scene(SceneParams())
    rig = default_rig("full")
    plan = plan_stations(scene, rig, PlanParams())
    params = ExtractionParams(code_bits=scene.n_bits)
    n_small = found_small = n_big = found_big = extra = wrong = 0
    err_small, err_big = [], []
    for st in (0, len(plan.stations) - 1):
        r = plan.stations.iloc[st]
        pose = planned_pose(r, PlatformMount())
        for res in render_rig(scene, rig, pose, RenderParams(), seed=st).values():
            truth = res.truth
            df = detect_targets(res.image, params)
            ok, idx = _match(df, truth[["ue_px", "ve_px"]].to_numpy())
            extra += len(df) - len(set(idx[ok]))
            diameter = 2 * truth.minor_px.to_numpy()
            uv = truth[["ue_px", "ve_px"]].to_numpy()
            got = df.code_id.to_numpy(dtype=float, na_value=0)[idx]
            want = truth.code_id.to_numpy(dtype=float, na_value=0)
            wrong += int((ok & (got > 0) & (got != want)).sum())
            small = truth.in_image.to_numpy() & (diameter > 4) & (diameter < 6)
            big = truth.in_image.to_numpy() & (diameter >= 6)
            n_small, found_small = n_small + small.sum(), found_small + (ok & small).sum()
            n_big, found_big = n_big + big.sum(), found_big + (ok & big).sum()
            for sel, errs in ((ok & small, err_small), (ok & big, err_big)):
                errs.append(df[["u_px", "v_px"]].to_numpy()[idx[sel]] - uv[sel])
    assert n_small > 100 and found_small / n_small >= 0.97
    assert found_big == n_big and extra == 0 and wrong == 0
    assert np.sqrt(np.mean(np.concatenate(err_small) ** 2)) <= 0.035
    assert np.sqrt(np.mean(np.concatenate(err_big) ** 2)) <= 0.02


def test_same_image_gives_bit_identical_observations(scenes):
    # Audits compare reprocessed runs against stored ones: an image measured again, after other
    # images, must give exactly the same table (OpenCV's IPP magnitude once varied in the
    # last bit from call to call, moving centres by 1 float32 ulp).
    images = [image for image, _ in scenes]
    first = [detect_targets(image) for image in images]
    for j in [2, 0, 1, 1, 0, 2]:
        pd.testing.assert_frame_equal(detect_targets(images[j]), first[j], check_exact=True)


def test_large_targets_are_found_and_keep_the_dots_printed_on_them():
    """No size cap by default: a 440 px light disc (a round plate) and a 260 px dark dot are
    measured, found by the coarser search passes; dark dots on the disc are not swallowed."""
    k = 4  # drawn at 4x, area-averaged: anti-aliased edges
    big = np.full((640 * k, 960 * k), 40, np.uint8)
    cv2.circle(big, (300 * k, 320 * k), 220 * k, 200, -1)
    dots = [(300 + dx, 320 + dy) for dx in (-100, 0, 100) for dy in (-100, 0, 100)]
    for u, v in dots:
        cv2.circle(big, (u * k, v * k), 10 * k, 60, -1)
    cv2.circle(big, (780 * k, 320 * k), 130 * k, 5, -1)
    img = cv2.resize(big, (960, 640), interpolation=cv2.INTER_AREA)
    img = (img + np.random.default_rng(1).normal(0, 1.5, img.shape)).clip(0, 255).astype(np.uint8)
    found = extract_targets(img)
    df = found.targets
    assert len(df) == 11 and found.n_too_large == 0
    # Drawn centre c (4x pixels, centre of the first = 0) is (c + 0.5) / k - 0.5 here.
    off = -(k - 1) / (2 * k)
    disc = df.loc[df.semi_major_px > 200].iloc[0]
    assert disc.polarity == "light" and abs(disc.semi_major_px - 220) < 1
    assert abs(disc.u_px - 300 - off) < 0.05 and abs(disc.v_px - 320 - off) < 0.05
    dark = df.loc[(df.semi_major_px > 100) & (df.semi_major_px < 200)].iloc[0]
    assert abs(dark.semi_major_px - 130) < 1 and abs(dark.u_px - 780 - off) < 0.05
    small = df.loc[df.semi_major_px < 20]
    ok, _ = _match(small, np.array(dots, float) + off, tol=0.1)
    assert ok.all() and (small.polarity == "dark").all()
    capped = extract_targets(img, ExtractionParams(max_diameter_px=300))
    assert len(capped.targets) == 10 and capped.n_too_large >= 1
