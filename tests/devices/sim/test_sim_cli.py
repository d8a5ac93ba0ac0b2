"""`python -m devices.sim.cli` (wired as `ivmp sim start`): ports printed, usable, clean stop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from devices.platform import Platform, Station
from devices.sim.simulator_set import quick_config

ROOT = Path(__file__).resolve().parents[3]


def test_main_prints_ports_serves_them_and_stops_on_sigterm(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "devices.sim.cli",
            "--time-scale",
            "50",
            "--seed",
            "1",
            "--dir",
            str(tmp_path / "ports"),
            "--truth-log",
            str(truth),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        ports = [proc.stdout.readline().strip() for _ in range(3)]
        assert [Path(p).name for p in ports] == ["agv", "platform", "trigger"]
        assert all(os.readlink(p).startswith("/dev/pts/") for p in ports)
        cfg = quick_config(time_scale=50.0)
        with Platform(cfg.platform, ports={Path(p).name: p for p in ports}) as platform:
            platform.move_to(Station(200.0, 0.0, 0.0, 600.0, 10.0, 0.0, 0.0))
            record = platform.trigger()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not any(os.path.lexists(p) for p in ports)
    rows = [json.loads(line) for line in truth.read_text().splitlines()]
    assert [r["trigger_counter"] for r in rows] == [record.counter]
    assert abs(rows[0]["pan_deg"] - 10.0) <= 0.5


def test_bad_config_is_one_line_and_exit_2(tmp_path: Path) -> None:
    (tmp_path / "platform.toml").write_text("[motion]\npoll_interval = 1\n")
    out = subprocess.run(
        [sys.executable, "-m", "devices.sim.cli", "--config", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and out.stderr.startswith("error: ")
    assert out.stdout == ""
