"""`ivmp extract` (contract 7) in a subprocess on the real images of ../shared/data, default options.

References (../shared/data/README.md): the TU Dresden sheet `in.jpg` carries the 12 IDs its peer
detector decoded on `out.jpg`; the DICe dot plate shows 80 dots, 3 of them hollow ("donuts").
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.flows.ivmp_process import ROOT, ivmp

SHARED = ROOT.parent / "shared" / "data"
SHEET = SHARED / "coded_targets_tu_dresden" / "in.jpg"
PLATE = SHARED / "stereo_dots_dice" / "CalB-sys2-0001_0.jpeg"
PEER_IDS = {1, 3, 24, 43, 44, 49, 50, 70, 71, 91, 106, 107}
needs_data = pytest.mark.skipif(not SHARED.is_dir(), reason=f"real data not found at {SHARED}")


@needs_data
def test_colour_sheet_and_dot_plate_with_default_options(tmp_path: Path) -> None:
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    out = ivmp("extract", str(SHEET), str(PLATE), str(bad), "--json")
    assert out.returncode == 2  # one image failed, the others were processed
    sheet, plate, failed = json.loads(out.stdout)

    # The colour JPEG, converted by luma: the peer's 12 IDs; 92 (noisy, blurred, left undecoded
    # by the peer) is the only one more, and every target on the sheet is coded.
    assert sheet["grey_conversion"] == "luma BT.601 (0.299 R + 0.587 G + 0.114 B)"
    ids = {t["code_id"] for t in sheet["targets"]}
    assert PEER_IDS <= ids <= PEER_IDS | {92}
    assert all({"u_px", "v_px", "code_id", "sigma_px"} <= set(t) for t in sheet["targets"])

    # The grey plate: 80 dots of ~96-106 px, 3 donuts, none coded, nothing rejected by size.
    assert plate["grey_conversion"] == "none" and plate["n_too_large"] == 0
    assert plate["n_targets"] == 80 and plate["n_coded"] == 0
    assert sum(t["is_donut"] for t in plate["targets"]) == 3
    assert max(2 * t["semi_major_px"] for t in plate["targets"]) > 100

    assert failed["error"] and failed["targets"] == [] and failed["grey_conversion"] is None
    assert "not a readable image" in out.stderr and "Traceback" not in out.stderr


@needs_data
def test_channel_choice_is_reported_and_used() -> None:
    out = ivmp("extract", str(SHEET), "--channel", "green", "--code-bits", "14", "--json")
    assert out.returncode == 0, out.stderr
    (res,) = json.loads(out.stdout)
    assert res["grey_conversion"] == "green channel"
    # Black-and-white print: the green channel alone reads the same codes.
    assert PEER_IDS <= {t["code_id"] for t in res["targets"]} <= PEER_IDS | {92}
    text = ivmp("extract", str(SHEET), "--channel", "purple")
    assert text.returncode == 2 and "invalid choice" in text.stderr
