"""Scene model: layout, IDs, truth tables, scale bars, the scene-file contract."""

from __future__ import annotations

import tomllib

import numpy as np
import pydantic
import pytest

from ivmp_core.errors import InputError
from ivmp_core.simulation.scene import SceneParams, build_scene, panel_rectangles
from ivmp_core.targets.codes import valid_codes


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneParams())


def test_default_scene_matches_the_paper(scene):
    panel = scene.kind == "panel"
    assert panel.sum() == 191
    assert (scene.kind == "bar").sum() == 4
    assert len(scene.bars) == 2
    assert ((scene.code_id > 0) & panel).sum() == 40
    assert len(np.unique(scene.target_id)) == len(scene.target_id)
    ant = scene.params.antenna
    assert (ant.length_mm, ant.width_mm) == (10000.0, 2500.0)


def test_ids_follow_the_code_scheme(scene):
    coded = scene.code_id > 0
    assert np.array_equal(scene.target_id[coded], scene.code_id[coded])
    assert scene.code_id[coded].max() <= len(valid_codes(scene.n_bits))
    assert scene.target_id[~coded].min() == 1001
    table = scene.targets_table()
    assert str(table["code_id"].dtype) == "Int64"
    assert table["code_id"].isna().sum() == (~coded).sum()


def test_truth_targets_contract(scene):
    truth = scene.truth_targets()
    assert list(truth.columns) == ["target_id", "x_mm", "y_mm", "z_mm"]
    assert truth["target_id"].dtype == np.int64
    assert all(truth[c].dtype == np.float64 for c in ("x_mm", "y_mm", "z_mm"))
    assert len(truth) == 191
    # y is the deformation (design plane y = 0), peak |dev| <= amplitude.
    dev = scene.deformation.deviation(truth["x_mm"], truth["z_mm"] - scene.params.antenna.bottom_mm)
    np.testing.assert_allclose(truth["y_mm"], dev, atol=1e-12)
    assert np.abs(truth["y_mm"]).max() <= 1.0 + 1e-12


def test_targets_inside_panels_and_clear_of_gaps():
    params = SceneParams.model_validate(
        {"antenna": {"panels": 4, "gap_mm": 30.0}, "targets": {"count": 150, "coded_count": 30}}
    )
    scene = build_scene(params)
    rects = panel_rectangles(params.antenna, params.targets.edge_margin_mm)
    panel = scene.kind == "panel"
    u = scene.centre_mm[panel, 0]
    v = scene.centre_mm[panel, 2] - params.antenna.bottom_mm
    inside = np.zeros(panel.sum(), dtype=bool)
    for u0, u1, v0, v1 in rects:
        inside |= (u >= u0 - 1e-9) & (u <= u1 + 1e-9) & (v >= v0 - 1e-9) & (v <= v1 + 1e-9)
    assert inside.all()
    assert set(scene.panel_id[panel]) == {0, 1, 2, 3}
    assert panel.sum() == 150


def test_normals_follow_the_deformed_surface(scene):
    np.testing.assert_allclose(np.linalg.norm(scene.normal, axis=1), 1.0, atol=1e-12)
    assert np.all(scene.normal[:, 1] < -0.99)  # facing the platform side (-y)
    panel = scene.kind == "panel"
    x, z = scene.centre_mm[panel, 0], scene.centre_mm[panel, 2] - scene.params.antenna.bottom_mm
    gu, gv = scene.deformation.gradient(x, z)
    np.testing.assert_allclose(scene.normal[panel, 0] / -scene.normal[panel, 1], gu, atol=1e-12)
    np.testing.assert_allclose(scene.normal[panel, 2] / -scene.normal[panel, 1], gv, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", scene.normal, scene.axis_x), 0.0, atol=1e-12)


def test_scale_bars_have_exact_lengths_and_clearance(scene):
    table = scene.scale_bars_table()
    assert list(table.columns) == [
        "bar_id",
        "target_id_a",
        "target_id_b",
        "length_mm",
        "certified_length_mm",
    ]
    ids = list(scene.target_id)
    panel = scene.kind == "panel"
    for bar in scene.bars:
        a = scene.centre_mm[ids.index(bar.target_id_a)]
        b = scene.centre_mm[ids.index(bar.target_id_b)]
        assert np.linalg.norm(b - a) == pytest.approx(bar.length_mm, abs=1e-9)
        # End targets stand height_mm in front of the (deformed) surface.
        assert a[1] < -scene.params.scale_bars.height_mm + 1.5
        # No panel target's mask under the bar: distance to the bar axis > half width + mask.
        d = (b - a) / np.linalg.norm(b - a)
        rel = scene.centre_mm[panel] - a
        t = np.clip(rel @ d, -40.0, bar.length_mm + 40.0)
        dist = np.linalg.norm(rel - t[:, None] * d, axis=1)
        assert np.all(dist > scene.params.scale_bars.width_mm / 2 + scene.mask_radius_mm[panel])
    directions = [np.abs(b.face_mm[1] - b.face_mm[0]) for b in scene.bars]
    assert directions[0][0] > directions[0][2] and directions[1][2] > directions[1][0]


def test_scene_file_maps_onto_params():
    text = """
seed = 4
[antenna]
length_mm = 6000.0
width_mm = 2000.0
[targets]
count = 120
[deformation]
kind = "twist"
amplitude_mm = 0.75
"""
    params = SceneParams.model_validate(tomllib.loads(text))
    scene = build_scene(params)
    assert (scene.kind == "panel").sum() == 120
    assert scene.params.deformation.kind == "twist"
    assert np.abs(scene.truth_targets()["y_mm"]).max() <= 0.75 + 1e-12
    with pytest.raises(pydantic.ValidationError):
        SceneParams.model_validate({"antenna": {"lenght_mm": 5000.0}})
    with pytest.raises(pydantic.ValidationError):
        SceneParams.model_validate({"deformation": {"kind": "ripple"}})


def test_deterministic_and_seeded(scene):
    again = build_scene(SceneParams())
    np.testing.assert_array_equal(again.centre_mm, scene.centre_mm)
    np.testing.assert_array_equal(again.rotation_deg, scene.rotation_deg)
    other = build_scene(SceneParams(seed=1))
    assert not np.array_equal(other.rotation_deg, scene.rotation_deg)
    with pytest.raises(ValueError):
        scene.centre_mm[0, 0] = 1.0


def test_impossible_scenes_are_rejected():
    with pytest.raises(InputError, match="valid 12-bit codes"):
        build_scene(SceneParams.model_validate({"targets": {"count": 400, "coded_count": 150}}))
    with pytest.raises(InputError, match="edge margin"):
        build_scene(SceneParams.model_validate({"antenna": {"length_mm": 150.0}}))
    with pytest.raises(InputError, match="scale bar"):
        build_scene(SceneParams.model_validate({"antenna": {"width_mm": 900.0}}))
