"""`ivmp calibrate` (contract 8) end to end on real stereo data, in subprocesses.

Tolerances against J.-Y. Bouguet's published calibration of the same 13 pairs:
- focal lengths 0.5 %: our joint-refinement sigma is 0.34 px (0.06 %), the two programs use
  different corner extractors and distortion models (Bouguet's example holds k3 = 0, OpenCV
  estimates it); we measure 0.00-0.07 %, so 0.5 % is ~8 sigma of ours and still fails on a
  wrong square size, a half-resolution image or a broken distortion model;
- principal point 2.5 px: sigma 0.46 px here, and it is the weakest intrinsic; we measure
  0.4-0.9 px;
- assistant_from_main against the per-pair relative poses implied by Bouguet's published
  per-view board poses (left/right_summary.txt): baseline within 1 mm (their single-pair
  baselines scatter by 0.5 mm), rotation within 0.2 deg.
DICe's dot plate: its own test accepts a stereo RMS below 0.75 px.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
DATA = ROOT.parent / "shared" / "data"
BOUGUET = DATA / "stereo_chessboard_bouguet"
DICE = DATA / "stereo_dots_dice"
CHESS = ["--board", "chessboard", "--cols", "9", "--rows", "6", "--spacing-mm", "30"]


def _need(path: Path) -> Path:
    if not path.is_dir():
        pytest.skip(f"shared data {path} not present (see ../shared/data/README.md)")
    return path


def ivmp_calibrate(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flows.cli", "calibrate", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _json(out: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert out.returncode == 0, out.stderr
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def _summary_poses(path: Path) -> list[np.ndarray]:
    """cam_from_board 4x4 matrices from Bouguet's per-view summary file."""
    text = path.read_text().split("extrinsics:")[1]
    blocks = re.split(r"i=\s*\d+", text)[1:]
    num = r"[-+]?\d+\.\d+(?:e[-+]\d+)?"
    return [np.array([float(x) for x in re.findall(num, b)]).reshape(4, 4) for b in blocks]


def _bouguet_relative_pose() -> tuple[np.ndarray, float]:
    """Median rotation vector and median baseline of right_from_left over Bouguet's views."""
    rel = [
        r @ np.linalg.inv(m)
        for m, r in zip(
            _summary_poses(BOUGUET / "left_summary.txt"),
            _summary_poses(BOUGUET / "right_summary.txt"),
            strict=True,
        )
    ]
    rvec = np.median([cv2.Rodrigues(x[:3, :3])[0].ravel() for x in rel], axis=0)
    return rvec, float(np.median([np.linalg.norm(x[:3, 3]) for x in rel]))


def test_bouguet_chessboard_matches_published_calibration() -> None:
    _need(BOUGUET)
    res = _json(
        ivmp_calibrate(
            "--main",
            str(BOUGUET / "left*.jpg"),
            "--assistant",
            str(BOUGUET / "right*.jpg"),
            *CHESS,
            "--json",
        )
    )
    published = {
        "main": {"fx": 533.00, "fy": 533.15, "cx": 341.59, "cy": 234.26},
        "assistant": {"fx": 536.98, "fy": 536.57, "cx": 326.47, "cy": 249.33},
    }
    ref_rvec, ref_baseline = _bouguet_relative_pose()
    rvec = np.radians(res["assistant_from_main"]["rotation_vector_deg"])
    angle = np.degrees(
        np.linalg.norm(cv2.Rodrigues(cv2.Rodrigues(rvec)[0] @ cv2.Rodrigues(ref_rvec)[0].T)[0])
    )
    lines = []
    for cam, ref in published.items():
        for k, v in ref.items():
            lines.append(
                f"{cam} {k} {res[cam][k]:.2f} ± {res[cam]['std'][k]:.2f} (Bouguet {v:.2f})"
            )
    lines.append(
        f"baseline {res['baseline_mm']:.2f} mm (Bouguet per-view median {ref_baseline:.2f})"
    )
    lines.append(f"rotation vs Bouguet per-view median {angle:.3f} deg; rms {res['rms_px']:.3f} px")
    report = "; ".join(lines)
    print(report)
    assert res["pairs_used"] == 13 and res["pairs_rejected"] == [], report
    assert res["rms_px"] < 0.5, report
    for cam, ref in published.items():
        assert abs(res[cam]["fx"] / ref["fx"] - 1) < 0.005, report
        assert abs(res[cam]["fy"] / ref["fy"] - 1) < 0.005, report
        assert abs(res[cam]["cx"] - ref["cx"]) < 2.5, report
        assert abs(res[cam]["cy"] - ref["cy"]) < 2.5, report
        assert len(res[cam]["dist"]) == 5
    assert abs(res["baseline_mm"] - ref_baseline) < 1.0, report
    assert angle < 0.2, report
    r = np.asarray(res["assistant_from_main"]["R"])
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
    # main -> assistant: the right camera sits ~100 mm along +x of the left, so t_x ~ -100 mm
    assert res["assistant_from_main"]["t_mm"][0] < -95


def test_dice_dot_plate_stereo_rms_below_dice_acceptance() -> None:
    _need(DICE)
    res = _json(
        ivmp_calibrate(
            "--main", str(DICE / "*_0.jpeg"), "--assistant", str(DICE / "*_1.jpeg"),
            "--board", "circles", "--cols", "10", "--rows", "8", "--spacing-mm", "3.5", "--json",
        )
    )  # fmt: skip
    print(
        f"DICe: rms {res['rms_px']:.3f} px, baseline {res['baseline_mm']:.2f} mm, "
        f"fx {res['main']['fx']:.0f} / {res['assistant']['fx']:.0f} px, "
        f"rotation {res['assistant_from_main']['rotation_angle_deg']:.2f} deg"
    )
    assert res["pairs_used"] == 14 and res["pairs_rejected"] == []
    assert res["rms_px"] < 0.75
    assert res["main"]["mono"]["n_views"] == res["assistant"]["mono"]["n_views"] == 14
    # A converging rig a few cm apart (~90 mm, ~28 deg); plausibility, not a reference.
    assert 50 < res["baseline_mm"] < 150
    assert 10 < res["assistant_from_main"]["rotation_angle_deg"] < 45


def test_text_report_on_three_pairs() -> None:
    _need(BOUGUET)
    out = ivmp_calibrate(
        "--main",
        str(BOUGUET / "left0[1-3].jpg"),
        "--assistant",
        str(BOUGUET / "right0[1-3].jpg"),
        *CHESS,
    )
    assert out.returncode == 0, out.stderr
    assert "baseline" in out.stdout and "assistant_from_main" in out.stdout
    assert "3 used, 0 rejected" in out.stdout


def _one_line_error(out: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert out.returncode == 2, (out.returncode, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ivmp: error:"), out.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_bad_inputs_exit_2_with_one_line(tmp_path: Path) -> None:
    _need(BOUGUET)
    left3 = [str(BOUGUET / f"left0{k}.jpg") for k in (1, 2, 3)]
    right3 = str(BOUGUET / "right0[1-3].jpg")

    _one_line_error(
        ivmp_calibrate("--main", str(tmp_path / "nothing*.png"), "--assistant", right3, *CHESS),
        "--main",
        "matches no file",
    )
    _one_line_error(
        ivmp_calibrate("--main", str(BOUGUET / "left0[1-4].jpg"), "--assistant", right3, *CHESS),
        "4 files",
        "3",
    )

    _one_line_error(
        ivmp_calibrate("--main", right3, "--assistant", right3, *CHESS), "the same files"
    )

    junk = tmp_path / "junk"
    junk.mkdir()
    for k in range(3):
        (junk / f"m{k}.jpg").write_bytes(b"not a jpeg at all")
    _one_line_error(
        ivmp_calibrate("--main", str(junk / "*.jpg"), "--assistant", right3, *CHESS), "m0.jpg"
    )

    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for k, src in enumerate(left3):
        image = cv2.imread(src)
        assert image is not None
        if k == 2:
            image = cv2.resize(image, (320, 240))
        cv2.imwrite(str(mixed / f"m{k}.png"), image)
    _one_line_error(
        ivmp_calibrate("--main", str(mixed / "*.png"), "--assistant", right3, *CHESS),
        "m2.png",
        "320 x 240",
    )

    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        cv2.imwrite(str(blank / f"a{k}.png"), np.full((480, 640), 128, np.uint8))
    _one_line_error(
        ivmp_calibrate(
            "--main", str(BOUGUET / "left0[1-3].jpg"), "--assistant", str(blank / "*.png"), *CHESS
        ),
        "board found in only 0 assistant",
        "need 3",
    )

    copies = tmp_path / "copies"
    copies.mkdir()
    for src in left3:
        shutil.copy(src, copies)
    _one_line_error(
        ivmp_calibrate(
            "--main", str(copies / "*.jpg"), "--assistant", right3,
            "--board", "chessboard", "--cols", "2", "--rows", "6", "--spacing-mm", "30",
        ),
        "cols",
    )  # fmt: skip
