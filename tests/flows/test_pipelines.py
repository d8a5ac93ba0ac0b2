"""Every pipeline's declaration (`flows.pipelines`): its stages, their inputs, and the stage
parameters each maps from the run's config.

The expected values were computed once on the code before the declarations moved into
`flows/pipelines.py` (issue 17; every stage's parameters compared equal there, for a default
config and the config below with every section set), and are kept here as what each follows
from: the value set in the config, or the parameter model's own default.
"""

from __future__ import annotations

from typing import Any

import pytest

from flows.config import build
from flows.inspection_config import InspectionConfig
from flows.network_config import NetworkConfig
from flows.pipelines import PIPELINES, pipeline_steps, stage_names
from flows.run_config import PointsConfig
from tasks.storage.store import StoreError

# Every section of the inspection config set away from its default.
FULL: dict[str, Any] = {
    "scene": {
        "seed": 7,
        "targets": {"count": 60},
        "deformation": {"kind": "twist", "amplitude_mm": 0.8},
    },
    "camera_profile": "quick",
    "plan": {"standoff_mm": 2600.0, "overlap": 0.7},
    "acquire": {"seed": 11},
    "calibrate": {"views": {"n_views": 12}},
    "extract": {"code_bits": 12},
    "reconstruct": {"min_coded_targets": 5},
    "adjust": {"reject_k": 3.5, "scale_distances": [["11", "12", 1000.0, 0.01]]},
    "flatness": {"method": "lsq", "exclude": [55], "include": ["u3"]},
    "report": {"tolerance_mm": 0.5, "title": "full"},
}
SOURCE: dict[str, Any] = {
    "run_id": "r0",
    "quiet": True,
    "points": {"sha256": "ab" * 32, "format": "csv"},
    "points_path": "/points.csv",
    "network": {
        "format": "aicon",
        "phc_sha256": "a" * 64,
        "ior_sha256": "b" * 64,
        "scale_sha256": "c" * 64,
    },
    "network_paths": {},
    "sweep_settings": [{"population": 20, "seed": 1}],
}
# The simulated scene's two bars (`SceneParams` default), as their certificates say.
SCENE_BARS = [
    {"bar_id": 1, "target_id_a": "41", "target_id_b": "42", "certified_length_mm": 1000.0},
    {"bar_id": 2, "target_id_a": "43", "target_id_b": "44", "certified_length_mm": 1000.0},
]
REFINED_BY_SELF_CALIBRATION = {
    "refine_sensor_from_rig": True,
    "refine_focal_length": True,
    "refine_principal_point": True,
    "refine_distortion": True,
    "propagate_calibration": False,
}

PHOTOGRAMMETRY = [
    ("calibrate", ()),
    ("extract", ("acquire",)),
    ("reconstruct", ("acquire", "calibrate", "extract")),
    ("adjust", ("acquire", "calibrate", "extract", "reconstruct")),
    ("flatness", ("adjust",)),
]
REPORT_INPUTS = ("acquire", "calibrate", "extract", "reconstruct", "adjust", "flatness")
STAGES: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "points": [("points", ()), ("flatness", ("points",)), ("report", ("points", "flatness"))],
    "inspection": [
        ("plan", ()),
        ("acquire", ("plan",)),
        *PHOTOGRAMMETRY,
        ("report", ("plan", *REPORT_INPUTS)),
    ],
    "replay": [("acquire", ()), *PHOTOGRAMMETRY, ("report", REPORT_INPUTS)],
    "observations": [
        ("plan", ()),
        ("acquire", ("plan",)),
        ("calibrate", ()),
        ("reconstruct", ("acquire", "calibrate")),
        ("adjust", ("acquire", "calibrate", "reconstruct")),
        ("flatness", ("adjust",)),
        ("report", ("acquire", "calibrate", "reconstruct", "adjust", "flatness")),
    ],
    "network": [
        ("network_import", ()),
        ("network_orient", ("network_import",)),
        ("network_adjust", ("network_import", "network_orient")),
        ("flatness", ("network_adjust",)),
        ("report", ("network_adjust", "flatness")),
    ],
}


def contains(actual: Any, expected: Any, path: str = "") -> list[str]:
    """Where `actual` differs from `expected` (dicts: only the keys `expected` names)."""
    if isinstance(expected, dict):
        if not isinstance(actual, dict):
            return [f"{path}: {actual!r} is not a mapping"]
        return [
            problem
            for key, value in expected.items()
            for problem in (
                contains(actual[key], value, f"{path}.{key}")
                if key in actual
                else [f"{path}.{key}: missing"]
            )
        ]
    if isinstance(expected, list):
        if not isinstance(actual, list) or len(actual) != len(expected):
            return [f"{path}: {actual!r} != {expected!r}"]
        return [
            p
            for i, (a, e) in enumerate(zip(actual, expected, strict=True))
            for p in contains(a, e, f"{path}[{i}]")
        ]
    return [] if actual == expected else [f"{path}: {actual!r} != {expected!r}"]


def params(pipeline: str, config: Any) -> dict[str, dict[str, Any]]:
    return {
        s.name: s.params(config, SOURCE).model_dump(mode="json") for s in pipeline_steps(pipeline)
    }


def inspection(data: dict[str, Any]) -> InspectionConfig:
    return build(InspectionConfig, data, "test").resolved()


@pytest.mark.parametrize("pipeline", sorted(STAGES))
def test_every_pipeline_declares_its_stages_and_inputs(pipeline: str) -> None:
    steps = pipeline_steps(pipeline)
    assert [(s.name, s.inputs) for s in steps] == STAGES[pipeline]
    assert all(s.spec.name == s.name for s in steps)


@pytest.mark.parametrize("base", sorted(STAGES))
def test_the_sweep_variant_is_the_base_up_to_the_points_then_the_sweep(base: str) -> None:
    names = [name for name, _ in STAGES[base]]
    flatness_inputs = dict(STAGES[base])["flatness"]
    steps = pipeline_steps(f"{base}:sweep")
    assert stage_names(f"{base}:sweep") == [*names[: names.index("flatness")], "sweep"]
    assert steps[-1].inputs == flatness_inputs


def test_unknown_pipelines_are_refused() -> None:
    assert sorted(PIPELINES) == sorted(STAGES)
    for name in ("nope", "inspection:nope", "points:sweep:sweep"):
        with pytest.raises(StoreError, match="unknown pipeline"):
            pipeline_steps(name)


def test_inspection_stage_parameters_of_a_config_with_every_section_set() -> None:
    got = params("inspection", inspection(FULL))
    expected = {
        "plan": {
            "scene": {"seed": 7, "targets": {"count": 60}, "deformation": {"kind": "twist"}},
            "plan": {"standoff_mm": 2600.0, "overlap": 0.7},
            "views": {"n_views": 12},
        },
        "acquire": {"seed": 11, "simulate": True, "replay": None},
        "calibrate": {"campaign": {"seed": 11}, "rig_file": None, "self_rig": None},
        "extract": {"code_bits": 12},
        "reconstruct": {"min_coded_targets": 5},
        "adjust": {
            "adjust": {"reject_k": 3.5, "refine_focal_length": False},
            # the scene's bars, then the known distance as certificate 1001
            "scale_bars": [
                *SCENE_BARS,
                {
                    "bar_id": 1001,
                    "target_id_a": "11",
                    "target_id_b": "12",
                    "certified_length_mm": 1000.0,
                    "certificate_u_mm": 0.01,
                    "kind": "distance",
                },
            ],
            "surface": {"exclude": ["55"], "include": ["u3"]},
        },
        "flatness": {"method": "lsq"},
        "report": {
            "report": {"tolerance_mm": 0.5, "title": "full"},
            "run_id": "r0",
            "camera_profile": "quick",
        },
    }
    assert list(got) == [name for name, _ in STAGES["inspection"]]
    assert [p for stage in expected for p in contains(got[stage], expected[stage], stage)] == []
    # The target selection is the adjust stage's, never the flatness stage's parameters.
    assert not {"surface", "exclude", "include"} & set(got["flatness"])
    assert "scale_distances" not in got["adjust"]["adjust"]


def test_inspection_stage_parameters_of_the_default_config() -> None:
    from ivmp_core.flatness.evaluation import FlatnessParams
    from ivmp_core.flatness.surface_membership import SurfaceSelectionParams
    from ivmp_core.photogrammetry.adjust_params import AdjustParams

    got = params("inspection", inspection({}))
    assert got["adjust"]["adjust"] == AdjustParams().model_dump(mode="json")
    assert contains(got["adjust"]["scale_bars"], SCENE_BARS) == []
    assert got["adjust"]["surface"] == SurfaceSelectionParams().model_dump(mode="json")
    assert got["flatness"] == FlatnessParams().model_dump(mode="json")
    assert (
        got["report"]["camera_profile"] == "full"
        and got["report"]["report"]["tolerance_mm"] is None
    )
    assert got["acquire"]["seed"] == 0 and got["plan"]["views"]["n_views"] == 16


def test_self_calibration_frees_every_intrinsic_and_the_relative_pose_in_the_adjustment() -> None:
    cfg = inspection({"calibrate": {"mode": "self"}, "adjust": {"scale_bars": []}})
    got_all = params("inspection", cfg)  # the demo in self mode: no plate campaign
    got = got_all["adjust"]
    assert contains(got, {"adjust": REFINED_BY_SELF_CALIBRATION, "scale_bars": []}) == []
    assert got_all["calibrate"]["campaign"] is None and got_all["calibrate"]["self_rig"]
    ordinary = params("inspection", inspection({}))["adjust"]["adjust"]
    assert not any(ordinary[k] == v for k, v in REFINED_BY_SELF_CALIBRATION.items())


def test_replay_and_observation_stages_map_the_config_as_the_inspection_does() -> None:
    cfg = inspection(FULL)
    full = params("inspection", cfg)
    replay = params("replay", cfg)
    assert replay == {k: v for k, v in full.items() if k != "plan"}
    observed = params("observations", cfg)
    for stage in ("plan", "reconstruct", "adjust", "flatness", "report"):
        assert observed[stage] == full[stage], stage
    # extraction's noise at the quick profile's binning 4 (0.015 px at full resolution)
    assert observed["acquire"]["noise_px"] == pytest.approx(0.06)
    assert observed["acquire"]["seed"] == 11
    assert contains(observed["calibrate"], {"seed": 11, "views": {"n_views": 12, "seed": 11}}) == []


def test_points_and_network_stage_parameters() -> None:
    points = params(
        "points",
        build(PointsConfig, {"flatness": {"method": "lsq"}, "report": FULL["report"]}, "t"),
    )
    assert points["points"] == SOURCE["points"]
    assert points["flatness"]["method"] == "lsq"
    assert (
        contains(points["report"], {"report": {"tolerance_mm": 0.5}, "camera_profile": None}) == []
    )
    data = {"network": {"exclude_points": [1087]}, "report": {"tolerance_mm": 0.5}}
    network = params("network", build(NetworkConfig, data, "t"))
    assert network["network_import"] == SOURCE["network"]
    assert network["network_orient"]["exclude_points"] == [1087]
    assert network["network_adjust"]["exclude_points"] == [1087]
    assert network["report"]["report"]["tolerance_mm"] == 0.5
    sweep = params("network:sweep", build(NetworkConfig, data, "t"))["sweep"]
    assert contains(sweep, {"settings": [{"population": 20, "seed": 1}]}) == []
