"""A scene too large for the memory limit is refused in one line, with the predicted size,
before a server, a store or any stage is started."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.network_size import check_network_memory, predicted_peak_mb

ROOT = Path(__file__).resolve().parents[2]


def test_prediction_grows_linearly_and_refuses_over_the_limit() -> None:
    small, large = predicted_peak_mb(191), predicted_peak_mb(5000)
    assert small < large < 4000  # the target: 5,000 targets within 4 GB
    assert predicted_peak_mb(10_000) - large == pytest.approx(
        large - predicted_peak_mb(0), rel=1e-9
    )
    with pytest.raises(InputError, match=r"5000 targets need about [\d,]+ MB .* limit of 100 MB"):
        check_network_memory(5000, 100.0, "scene x")
    check_network_memory(191, 4000.0, "scene x")  # fits: no error


def test_demo_refuses_a_scene_over_the_limit_in_one_line(tmp_path: Path) -> None:
    env = {**os.environ, "IVMP_STORE": str(tmp_path / "store")}
    scene = ROOT / "configs" / "scenes" / "reflector_20m.toml"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "flows.cli",
            "demo",
            "--scene",
            str(scene),
            "--simulate",
            "observations",
            "--set",
            "memory_limit_mb=1000",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "5000 targets need about" in lines[0], out.stderr
    assert "limit of 1,000 MB" in lines[0] and "Traceback" not in out.stderr
    assert not (tmp_path / "store").exists()  # nothing was started or stored
