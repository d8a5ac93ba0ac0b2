"""`ivmp network DIR --format aicon` end to end (contract 14), on a synthetic AICON project."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from ivmp_core.photogrammetry.aicon_format import ImagePoints, format_phc, parse_obc, parse_phc
from ivmp_core.photogrammetry.photogrammetric_camera import format_ior
from ivmp_core.simulation.target_network import simulate
from tests.flows.ivmp_process import ivmp


def write_project(folder: Path, camera_of_last_row: int = 1) -> tuple[Path, int]:
    """AICON files of a synthetic network; returns (folder, number of points)."""
    data, cam, _, pts = simulate(seed=7, n_images=14, grid=6)
    folder.mkdir(parents=True, exist_ok=True)
    cams = np.ones(len(data.xy_mm), dtype=np.int64)
    cams[-1] = camera_of_last_row
    obs = ImagePoints(
        data.image_ids[data.image_index],
        data.point_ids[data.point_index],
        cams,
        data.xy_mm,
        np.arange(1, len(cams) + 1),
    )
    (folder / "net.phc").write_text(format_phc(obs, 0.0005, np.zeros_like(data.xy_mm)))
    start = cam.with_values(cam.values * np.r_[1.001, 0, 0, 0.9, 0.9, 0, 0, 0, 1, 1])
    (folder / "net.ior").write_text(format_ior([start]))
    a, b = data.point_ids[data.distance_points[0]]
    (folder / "net.scale").write_text(f'0 "bar" {a} {b} {data.distance_mm[0]:.4f} 0.0100 1\n')
    return folder, len(pts)


@pytest.mark.server
def test_network_run_json_contract_export_and_audit(
    prefect_server: dict[str, str], tmp_path: Path
) -> None:
    folder, n_points = write_project(tmp_path / "project")
    env = {**prefect_server, "IVMP_STORE": str(tmp_path / "store")}
    out = ivmp(
        "network",
        str(folder),
        "--format",
        "aicon",
        "--json",
        "--export",
        str(tmp_path / "out"),
        env=env,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("run_id", "run_dir", "report", "sigma0_mm", "redundancy", "n_points"):
        assert key in summary, key
    assert summary["n_points"] == n_points and Path(summary["report"]).is_file()
    assert summary["sigma0_mm"] == pytest.approx(0.0005, rel=0.1)
    obc = parse_obc((tmp_path / "out" / "net.obc").read_text())
    assert len(obc) == n_points
    phc = parse_phc((tmp_path / "out" / "net.phc").read_text())
    assert len(phc.point_id) == len(parse_phc((folder / "net.phc").read_text()).point_id)
    audit = ivmp("audit", summary["run_id"], env=env)
    assert audit.returncode == 0, audit.stdout + audit.stderr


def test_network_bad_input_is_one_line(tmp_path: Path) -> None:
    folder, _ = write_project(tmp_path / "project", camera_of_last_row=5)
    out = ivmp(
        "network",
        str(folder),
        "--format",
        "aicon",
        env={**os.environ, "IVMP_STORE": str(tmp_path / "s")},
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert (
        len(lines) == 1 and "net.phc line" in lines[0] and "camera 5 is not in net.ior" in lines[0]
    ), lines
    assert not (tmp_path / "s").exists()  # nothing was started or stored
    (folder / "net.ior").unlink()
    out = ivmp("network", str(folder), "--format", "aicon")
    assert out.returncode == 2 and "no .ior file" in out.stderr
