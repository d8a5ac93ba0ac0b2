"""`ivmp nightly`: config errors, run-now reruns stored runs, serve registers the cron deployment."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.flows.ivmp_process import ROOT, _record, _run, ivmp, two_plane_points

DEPLOYMENT = "ivmp-nightly/nightly"

# Run in a subprocess: this test process must not import Prefect with someone else's settings.
_QUERY = """
import asyncio, json, sys
from prefect.client.orchestration import get_client

async def main():
    async with get_client() as client:
        dep = await client.read_deployment_by_name(sys.argv[1])
        print(json.dumps({"schedules": [s.schedule.model_dump(mode="json") for s in dep.schedules],
                          "parameters": dep.parameters, "paused": dep.paused}))

asyncio.run(main())
"""


@pytest.fixture
def store_env(prefect_server: dict[str, str], tmp_path: Path) -> dict[str, str]:
    return {**prefect_server, "IVMP_STORE": str(tmp_path / "store")}


def _api_env(env: dict[str, str]) -> dict[str, str]:
    state = json.loads((Path(env["IVMP_HOME"]) / "prefect" / "server.json").read_text())
    return {**env, "PREFECT_API_URL": state["api_url"]}


def _runs(env: dict[str, str]) -> list[dict]:
    runs = Path(env["IVMP_STORE"]) / "runs"
    return [_record(env, p.name) for p in sorted(runs.iterdir())] if runs.is_dir() else []


@pytest.mark.parametrize(
    ("toml", "words"),
    [
        ('crn = "0 2 * * *"\n', "unknown key crn"),
        ('cron = "0 2 * *"\n', "cron"),
        ('cron = "0 25 * * *"\n', "hour"),
        ('timezone = "Mars/Olympus"\n', "timezone"),
        ("limit = 0\n", "limit"),
    ],
)
def test_config_errors_are_one_line(tmp_path: Path, toml: str, words: str) -> None:
    cfg = tmp_path / "nightly.toml"
    cfg.write_text(toml)
    for action in ("run-now", "serve"):
        out = ivmp(
            "nightly", action, "--config", str(cfg), env={**os.environ, "IVMP_HOME": str(tmp_path)}
        )
        assert out.returncode == 2, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and str(cfg) in lines[0] and words in lines[0], out.stderr


def test_default_config_file_is_valid() -> None:
    from flows.nightly_config import DEFAULT_CONFIG, NightlyConfig, load_nightly

    assert load_nightly(None) == NightlyConfig() and DEFAULT_CONFIG.is_file()


@pytest.mark.server
def test_run_now_reruns_the_latest_runs(store_env: dict[str, str], tmp_path: Path) -> None:
    first = _run(store_env, "flatness", str(two_plane_points(tmp_path / "a.csv")), "--store")
    second = _run(
        store_env, "flatness", str(two_plane_points(tmp_path / "b.csv", 0.25, seed=2)), "--store"
    )
    cfg = tmp_path / "nightly.toml"
    cfg.write_text(
        'select = "latest"\nlimit = 2\nfrom_stage = "flatness"\nset = ["flatness.method=\\"lsq\\""]\n'
    )
    out = _run(store_env, "nightly", "run-now", "--config", str(cfg))
    assert out["state"] == "Completed"
    by_parent = {r["parent_run"]: r for r in out["runs"]}
    assert set(by_parent) == {first["run_id"], second["run_id"]}
    for parent, gap in ((first, 0.5), (second, 0.25)):
        row = by_parent[parent["run_id"]]
        assert row["status"] == "complete" and row["flatness_mm"] == pytest.approx(gap, abs=1e-9)
        rec, old = _record(store_env, row["run_id"]), _record(store_env, parent["run_id"])
        assert rec["status"] == "complete" and rec["parent_run"] == parent["run_id"]
        assert rec["from_stage"] == "flatness" and rec["overrides"] == ['flatness.method="lsq"']
        assert rec["config"]["flatness"]["method"] == "lsq" != old["config"]["flatness"]["method"]
        assert rec["stages"]["points"]["cached"] is True
        assert rec["stages"]["points"]["key"] == old["stages"]["points"]["key"]
        assert rec["stages"]["flatness"]["cached"] is False
        assert rec["stages"]["flatness"]["key"] != old["stages"]["flatness"]["key"]
        assert ivmp("audit", row["run_id"], env=store_env).returncode == 0

    # A run that fails is named, the others go on, and the flow ends Failed (exit 1).
    cfg.write_text(f'select = ["20990101-000000-000000", "{first["run_id"]}"]\n')
    res = ivmp("nightly", "run-now", "--config", str(cfg), "--json", env=store_env)
    assert res.returncode == 1, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["state"] == "Failed"
    bad, good = out["runs"]
    assert bad["status"] == "failed" and "not found" in bad["error"] and bad["run_id"] is None
    assert good["status"] == "complete" and _record(store_env, good["run_id"])["parent_run"]
    art = subprocess.run(
        [sys.executable, "-m", "prefect", "artifact", "inspect", "ivmp-nightly", "--limit", "1"]
        + ["-o", "json"],
        env=_api_env(store_env),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert art.returncode == 0, art.stderr
    markdown = json.loads(art.stdout)[0]["data"]
    assert f"| {first['run_id']} | {good['run_id']} | complete | 0.500000 |" in markdown
    assert "| 20990101-000000-000000 |  | failed |" in markdown and "not found" in markdown


@pytest.mark.server
def test_serve_registers_the_cron_deployment_and_runs_it(
    store_env: dict[str, str], tmp_path: Path
) -> None:
    parent = _run(store_env, "flatness", str(two_plane_points(tmp_path / "a.csv")), "--store")
    cfg = tmp_path / "nightly.toml"
    cfg.write_text('cron = "17 4 * * 2"\ntimezone = "Europe/Berlin"\n')
    api_env = _api_env(store_env)
    serve = subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "nightly", "serve", "--config", str(cfg)],
        cwd=ROOT,
        env=store_env,
        stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "serve.log").open("w"),
        start_new_session=True,
    )
    try:
        dep: dict = {}
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and serve.poll() is None:
            q = subprocess.run(
                [sys.executable, "-c", _QUERY, DEPLOYMENT],
                env=api_env,
                capture_output=True,
                text=True,
                timeout=60,
            )
            dep = json.loads(q.stdout) if q.returncode == 0 else {}
            if dep and dep["parameters"].get("store_root") == store_env["IVMP_STORE"]:
                break
            time.sleep(1)
        assert serve.poll() is None, (tmp_path / "serve.log").read_text()
        assert dep["schedules"] == [
            {"cron": "17 4 * * 2", "timezone": "Europe/Berlin", "day_or": True}
        ]
        assert dep["parameters"]["settings"]["from_stage"] == "flatness"
        assert dep["paused"] is False

        trigger = subprocess.run(
            [sys.executable, "-m", "prefect", "deployment", "run", DEPLOYMENT],
            env=api_env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert trigger.returncode == 0, trigger.stderr
        children: list[dict] = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not children:
            children = [
                r
                for r in _runs(store_env)
                if r["parent_run"] == parent["run_id"] and r["status"] == "complete"
            ]
            time.sleep(1)
        assert children, (tmp_path / "serve.log").read_text()
        assert children[0]["from_stage"] == "flatness"
        assert children[0]["stages"]["points"]["cached"] is True
    finally:
        serve.send_signal(signal.SIGTERM)
        try:
            code = serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(serve.pid, signal.SIGKILL)
            code = serve.wait(timeout=10)
    assert code == 0, (tmp_path / "serve.log").read_text()
