"""The extract stage on real photographs: MMVII's CERN-coded carbon panel (../shared/data).

No truth is used (the independent reference is held back): the checks are internal. Every
number decoded must name one physical target, so a number is never read twice in one image
and the decoded targets of two frames map onto each other by the panel's plane homography,
except the three raised targets, which are off the plane in every pair (parallax).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ivmp_core.errors import InputError
from ivmp_core.targets.code_consistency import check_consistency
from ivmp_core.targets.detection import ExtractionParams
from tasks.prefect_tasks import extract_image_task, extract_task
from tasks.stages.extract import SUMMARY_FILE, apply_family_choice, cross_check
from tasks.storage.schemas import IMAGES, OBSERVATIONS
from tasks.storage.store import StageRef, Store
from tests.conftest import shared_data

RAISED = (72, 73, 74)  # off the plane in every pair of frames (measured, bench/extract_real.py)


def _run(names: list[str]) -> tuple[list[tuple[pd.DataFrame, dict]], dict, dict]:
    folder = shared_data("circ_coded_panel_mmvii", "images")
    params = ExtractionParams(code_family="auto")
    results = [extract_image_task.fn((str(folder / f"{n}_Scaled.tif"), n), params) for n in names]
    results, choice = apply_family_choice(results, "auto")
    results, report = cross_check(results)
    return results, choice.as_dict(), report


def _check(results: list[tuple[pd.DataFrame, dict]]) -> pd.DataFrame:
    obs = pd.concat([t for t, _ in results], ignore_index=True)
    for (targets, status), image in zip(results, obs["image_id"].unique(), strict=True):
        codes = targets["code_id"].dropna()
        assert not codes.duplicated().any(), f"a number read twice in {image}"
        assert status["error"] is None and status["n_coded"] == len(codes)
        assert status["n_uncoded"] == len(targets) - len(codes)
        assert status["code_family"] in ("aicon14", "cern14")
        assert isinstance(json.loads(status["rejected"]), dict)
        assert (targets["sigma_px"] > 0).all() and (targets["sigma_px"] < 0.5).all()
    return obs


def test_four_frames_decode_consistently() -> None:
    results, choice, report = _run(["043_0021", "671_0021", "043_0023", "671_0023"])
    assert "cern14" in (choice["code_family"], *choice["equivalent"])
    assert choice["consistent_decodes"]["aicon12"] < 0.2 * choice["consistent_decodes"]["cern14"]
    obs = _check(results)
    coded = obs[obs["code_id"].notna()]
    assert coded["code_id"].nunique() >= 65
    assert report["pairs"] == 6
    check = check_consistency(obs, tolerance_px=24.0)
    assert set(check.off_plane) <= set(RAISED) and check.suspect == ()
    # A number seen in one of the four frames only cannot be confirmed and loses its number
    # (here 37, decoded in 043_0023 alone; it is confirmed in the full set).
    assert len(report["demoted"]) <= 2
    on_plane = ~pd.Series(check.residual_code_id).isin(RAISED).to_numpy()
    assert float(pd.Series(check.residual_px[on_plane]).median()) < 1.5


@pytest.mark.slow
def test_all_39_frames_every_number_one_target() -> None:
    folder = shared_data("circ_coded_panel_mmvii", "images")
    names = sorted(p.name.removesuffix("_Scaled.tif") for p in folder.glob("*_Scaled.tif"))
    assert len(names) == 39
    results, choice, report = _run(names)
    obs = _check(results)
    coded = obs[obs["code_id"].notna()]
    per_number = coded.groupby("code_id")["image_id"].nunique()
    assert len(per_number) >= 73 and per_number.min() >= 10
    assert tuple(report["off_plane"]) == RAISED
    assert report["demoted"] == []
    assert sum(s["n_coded"] for _, s in results) >= 2000


def _acquire_stage(store: Store, files: dict[str, np.ndarray]) -> StageRef:
    """A minimal stored `acquire` stage holding ``files`` (image_id -> grey image)."""
    key = "0123456789abcdef0123"
    with (
        store.lock("acquire", key),
        store.write_stage("acquire", key, version=1, params={}, inputs={}) as writer,
    ):
        rows = []
        for image_id, image in files.items():
            path = writer.path / f"{image_id}.png"
            cv2.imwrite(str(path), image)
            rows.append(
                (image_id, -1, "main", path.name, "0" * 64, image.shape[1], image.shape[0], 8)
            )
        writer.write_table(IMAGES, pd.DataFrame(rows, columns=IMAGES.column_names))
    ref = store.lookup("acquire", key)
    assert ref is not None
    return ref


def test_stage_says_which_family_and_refuses_a_run_without_codes(tmp_path: Path) -> None:
    folder = shared_data("circ_coded_panel_mmvii", "images")
    frames = {
        n: cv2.imread(str(folder / f"{n}_Scaled.tif"), cv2.IMREAD_GRAYSCALE)
        for n in ("043_0035", "671_0035")
    }
    store = Store(tmp_path / "store")
    inputs = {"acquire": _acquire_stage(store, frames)}
    result = extract_task.fn(str(store.root), ExtractionParams(code_family="auto"), inputs)
    stage = Path(result.ref.dir)
    summary = json.loads((stage / SUMMARY_FILE).read_text())
    assert "cern14" in (summary["code_family"], *summary["equivalent"])
    assert summary["requested"] == "auto" and summary["consistency"]["pairs"] == 1
    status = pd.read_parquet(stage / "extraction_status.parquet")
    obs = pd.read_parquet(stage / "observations.parquet")
    assert (status["n_coded"] >= 45).all() and status["code_family"].eq(
        summary["code_family"]
    ).all()
    assert list(obs.columns) == OBSERVATIONS.column_names
    assert obs.groupby("image_id")["code_id"].apply(lambda c: c.dropna().is_unique).all()
    # Photos without any code (uncoded dots only): one line naming the problem, no stage.
    dots = np.full((400, 600), 20, np.uint8)
    for k in range(12):
        cv2.circle(dots, (50 + 45 * k, 100 + 15 * (k % 3)), 8, 220, -1, cv2.LINE_AA)
    bare = Store(tmp_path / "bare")
    params = ExtractionParams(code_family="auto")
    with pytest.raises(InputError, match="stage extract: no coded target decodes in any of 1"):
        extract_task.fn(str(bare.root), params, {"acquire": _acquire_stage(bare, {"d": dots})})
    assert not list((bare.root / "stages").glob("extract/*"))
