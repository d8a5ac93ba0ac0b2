"""The extract stage's per-image status row: grey conversion and size-cap rejections are counted."""

from __future__ import annotations

from pathlib import Path

import pytest

from ivmp_core.targets.detection import ExtractionParams
from tasks.prefect_tasks import extract_image_task
from tasks.storage.schemas import EXTRACTION_STATUS

DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data"
SHEET = DATA / "coded_targets_tu_dresden" / "in.jpg"


@pytest.mark.skipif(not SHEET.is_file(), reason=f"real data not found at {SHEET}")
def test_status_row_says_how_the_image_became_grey_and_what_the_cap_rejected(tmp_path: Path):
    targets, status = extract_image_task.fn((str(SHEET), "sheet"), ExtractionParams())
    assert set(status) == set(EXTRACTION_STATUS.column_names)
    assert status["grey_conversion"] == "luma BT.601 (0.299 R + 0.587 G + 0.114 B)"
    assert status["n_too_large"] == 0 and status["n_targets"] == len(targets) == 13
    assert (targets["image_id"] == "sheet").all()
    # The largest dot on the sheet is ~23 px across: a 15 px cap rejects it and says so.
    small, capped = extract_image_task.fn(
        (str(SHEET), "sheet"), ExtractionParams(max_diameter_px=15)
    )
    assert capped["n_too_large"] >= 1 and (2 * small["semi_major_px"] <= 15).all()
    assert (2 * targets["semi_major_px"] > 15).sum() >= 1
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"no")
    empty, failed = extract_image_task.fn((str(bad), "bad"), ExtractionParams(channel="green"))
    assert failed["grey_conversion"] is None and failed["error"] and len(empty) == 0
