"""`ivmp nightly` across a Prefect process work pool: workers, exactly-once, a killed worker.

The long test (30 runs, one worker SIGKILLed mid-run) is `slow`; the default ones check the pool
path on two runs, the wait for a missing worker and the refusal of an unreachable store.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.flows.ivmp_process import ROOT, _record, ivmp

# Creates n point-file runs with `ivmp flatness --store` in one process (one Prefect import, not
# n): prints their run ids as JSON.
_MAKE_RUNS = """
import contextlib, io, json, sys
import numpy as np, pandas as pd
from flows.cli import main
out, ids = sys.argv[1], []
for i in range(int(sys.argv[2])):
    rng = np.random.default_rng(i)
    xy = rng.uniform(0, 1000, size=(60, 2))
    z = np.concatenate([rng.uniform(0.05, 0.45, 54), np.zeros(3), np.full(3, 0.5)])
    path = f"{out}/points{i}.csv"
    pd.DataFrame({"x": xy[:, 0], "y": xy[:, 1], "z": z}).to_csv(path, index=False)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["flatness", path, "--store", "--json"]) == 0
    ids.append(json.loads(buf.getvalue().strip().splitlines()[-1])["run_id"])
print(json.dumps(ids))
"""

# `held PID`: waits for a child flow run that process PID's flow-run subprocess is running
# and prints it; `FLOW_RUN_ID`: that flow run's states.
_QUERY = """
import json, sys, time
from pathlib import Path
from uuid import UUID
from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterName
from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterState
from prefect.client.schemas.filters import FlowRunFilterStateType

def ppid(pid):
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None

with get_client(sync_client=True) as c:
    if sys.argv[1] == "held":
        running = FlowRunFilter(
            state=FlowRunFilterState(type=FlowRunFilterStateType(any_=["RUNNING"]))
        )
        deployment = DeploymentFilter(name=DeploymentFilterName(any_=["rerun"]))
        deadline = time.monotonic() + 900
        while time.monotonic() < deadline:
            for r in c.read_flow_runs(flow_run_filter=running, deployment_filter=deployment):
                if r.infrastructure_pid and ppid(int(r.infrastructure_pid)) == int(sys.argv[2]):
                    print(json.dumps({"id": str(r.id), "pid": int(r.infrastructure_pid),
                                      "parent_run": r.parameters.get("parent_run")}))
                    sys.exit(0)
            time.sleep(0.5)
        sys.exit("no run of that worker seen running")
    else:
        states = c.read_flow_run_states(UUID(sys.argv[1]))
        print(json.dumps([{"type": s.type.value, "message": s.message,
                           "unix": s.timestamp.timestamp()} for s in states]))
"""


def _api_env(env: dict[str, str]) -> dict[str, str]:
    state = json.loads((Path(env["IVMP_HOME"]) / "prefect" / "server.json").read_text())
    return {**env, "PREFECT_API_URL": state["api_url"]}


def _query(env: dict[str, str], *args: str) -> Any:
    out = subprocess.run(
        [sys.executable, "-c", _QUERY, *args],
        env=_api_env(env),
        capture_output=True,
        text=True,
        timeout=1000,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _make_runs(env: dict[str, str], tmp_path: Path, n: int) -> list[str]:
    out = subprocess.run(
        [sys.executable, "-c", _MAKE_RUNS, str(tmp_path), str(n)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return list(json.loads(out.stdout.strip().splitlines()[-1]))


def _config(tmp_path: Path, pool: str, **extra: object) -> Path:
    cfg = tmp_path / "nightly.toml"
    lines = [
        'select = "latest"',
        "limit = 30",
        'from_stage = "flatness"',
        'set = ["flatness.method=\\"lsq\\""]',
        f'pool = "{pool}"',
        "concurrency = 2",
        "retry_delay_s = [2]",
        *(f"{k} = {json.dumps(v)}" for k, v in extra.items()),
    ]
    cfg.write_text("\n".join(lines) + "\n")
    return cfg


def _start_worker(env: dict[str, str], cfg: Path, name: str, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "nightly", "worker", "--config", str(cfg)]
        + ["--name", name],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=log.open("w"),
        start_new_session=True,
    )


def _descendants(pid: int) -> list[int]:
    """Every process below `pid` (Prefect starts a flow run in a session of its own)."""
    try:
        kids = [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []
    return kids + [d for k in kids for d in _descendants(k)]


def _stop(worker: subprocess.Popen[bytes]) -> None:
    for pid in [worker.pid, *_descendants(worker.pid)]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    worker.wait(timeout=30)


def _audit_all(env: dict[str, str], run_ids: list[str]) -> dict[str, int]:
    code = (
        "import contextlib, io, json, sys\nfrom flows.cli import main\nout = {}\n"
        "for r in sys.argv[1:]:\n    with contextlib.redirect_stdout(io.StringIO()):\n"
        "        out[r] = main(['audit', r])\nprint(json.dumps(out))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code, *run_ids],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return dict(json.loads(res.stdout.strip().splitlines()[-1]))


def _check_exactly_once(env: dict[str, str], out: dict, parents: list[str]) -> list[dict]:
    """Every parent once in the result and the summary, one complete rerun each in the store."""
    rows = out["runs"]
    assert sorted(r["parent_run"] for r in rows) == sorted(parents)
    assert all(r["status"] == "complete" for r in rows), rows
    store = Path(env["IVMP_STORE"])
    summaries = list(store.glob("nightly/*/summary.json"))
    assert len(summaries) == 1
    summary = json.loads(summaries[0].read_text())
    assert [r["parent_run"] for r in summary["runs"]] == [r["parent_run"] for r in rows]
    records = sorted(p.stem for p in summaries[0].parent.glob("*.json") if p.stem != "summary")
    assert records == sorted(parents)
    reruns = [
        rec
        for p in sorted((store / "runs").iterdir())
        if (rec := _record(env, p.name))["parent_run"] in parents
    ]
    assert sorted(r["run_id"] for r in reruns) == sorted(r["run_id"] for r in rows)
    assert all(r["status"] == "complete" for r in reruns)
    for rec in reruns:
        assert rec["config"]["flatness"]["method"] == "lsq"
        assert rec["stages"]["points"]["cached"] is True
    audits = _audit_all(env, [r["run_id"] for r in rows])
    assert set(audits.values()) == {0}, audits
    return rows


@pytest.fixture
def store_env(prefect_server: dict[str, str], tmp_path: Path) -> dict[str, str]:
    return {**prefect_server, "IVMP_STORE": str(tmp_path / "store")}


def test_worker_refuses_a_store_it_cannot_reach_and_a_config_without_pool(
    tmp_path: Path,
) -> None:
    env = {**os.environ, "IVMP_HOME": str(tmp_path / "home")}
    cfg = _config(tmp_path, "nowhere")
    res = ivmp("nightly", "worker", "--config", str(cfg), "--store", str(tmp_path / "no"), env=env)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "not reachable from" in lines[0] and str(tmp_path / "no") in lines[0]
    bare = tmp_path / "bare.toml"
    bare.write_text('select = "latest"\n')
    for action in ("worker", "deploy"):
        res = ivmp("nightly", action, "--config", str(bare), env=env)
        assert res.returncode == 2 and "no `pool`" in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "home").exists()  # refused before any server was started


@pytest.mark.server
def test_no_worker_makes_the_nightly_wait_saying_so_then_give_up(
    store_env: dict[str, str], tmp_path: Path
) -> None:
    cfg = _config(tmp_path, "pool-without-workers", worker_wait_s=6, note_every_s=2)
    cfg.write_text(
        cfg.read_text().replace('select = "latest"', 'select = ["20261224-010203-abcdef"]')
    )
    t0 = time.monotonic()
    res = ivmp("nightly", "run-now", "--config", str(cfg), env=store_env)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    notes = [ln for ln in lines if "no worker polling pool pool-without-workers ever" in ln]
    assert len(notes) >= 2 and "ivmp nightly worker" in notes[0], res.stderr
    assert lines[-1].startswith("ivmp: error: no worker polling pool pool-without-workers")
    assert "gave up after" in lines[-1] and "Traceback" not in res.stderr
    assert time.monotonic() - t0 < 120
    assert not (Path(store_env["IVMP_STORE"]) / "runs").exists()  # nothing was rerun


@pytest.mark.server
def test_two_workers_rerun_each_stored_run_once(store_env: dict[str, str], tmp_path: Path) -> None:
    parents = _make_runs(store_env, tmp_path, 2)
    cfg = _config(tmp_path, "pool-two-runs")
    cfg.write_text(
        cfg.read_text().replace('select = "latest"', f"select = {json.dumps(parents * 2)}")
    )  # each run listed twice: still rerun once
    assert ivmp("nightly", "deploy", "--config", str(cfg), env=store_env).returncode == 0
    workers = [_start_worker(store_env, cfg, n, tmp_path / f"{n}.log") for n in ("wa", "wb")]
    try:
        res = ivmp("nightly", "run-now", "--config", str(cfg), "--json", env=store_env)
    finally:
        for w in workers:
            _stop(w)
    assert res.returncode == 0, res.stderr + (tmp_path / "wa.log").read_text()[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["state"] == "Completed"
    rows = _check_exactly_once(store_env, out, parents)
    assert all([a["state"] for a in r["attempts"]] == ["COMPLETED"] for r in rows)


@pytest.mark.slow
@pytest.mark.server
@pytest.mark.timeout(3600)  # 30 runs stored, then reprocessed by two workers on 2 shared cores
def test_killed_worker_run_is_crashed_and_retried_and_every_run_recorded_once(
    store_env: dict[str, str], tmp_path: Path
) -> None:
    parents = _make_runs(store_env, tmp_path, 30)
    crash_after_s = 45.0
    cfg = _config(tmp_path, "pool-kill", crash_after_s=crash_after_s)
    assert ivmp("nightly", "deploy", "--config", str(cfg), env=store_env).returncode == 0
    logs = {n: tmp_path / f"{n}.log" for n in ("wa", "wb")}
    victim = _start_worker(store_env, cfg, "wa", logs["wa"])
    survivor = _start_worker(store_env, cfg, "wb", logs["wb"])
    nightly = subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "nightly", "run-now", "--config", str(cfg), "--json"],
        cwd=ROOT,
        env=store_env,
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "nightly.log").open("w"),
        text=True,
    )
    try:
        held = _query(store_env, "held", str(victim.pid))  # a run of the victim's, mid-run
        _stop(victim)  # SIGKILL: the worker and its flow-run process, as a machine dies
        killed_unix = time.time()
        stdout, _ = nightly.communicate(timeout=1800)
    finally:
        for worker in (victim, survivor):
            if worker.poll() is None:
                _stop(worker)
        if nightly.poll() is None:
            nightly.kill()
    assert nightly.returncode == 0, (tmp_path / "nightly.log").read_text()[-3000:]
    out = json.loads(stdout.strip().splitlines()[-1])
    assert out["state"] == "Completed"
    rows = {r["parent_run"]: r for r in _check_exactly_once(store_env, out, parents)}
    retried = rows[held["parent_run"]]
    assert [a["state"] for a in retried["attempts"]] == ["CRASHED", "COMPLETED"]
    assert retried["attempts"][0]["flow_run_id"] == held["id"]
    assert "no heartbeat" in retried["attempts"][0]["message"]
    others = [r for p, r in rows.items() if p != held["parent_run"]]
    assert all([a["state"] for a in r["attempts"]] == ["COMPLETED"] for r in others)
    states = _query(store_env, held["id"])
    crashed = [s for s in states if s["type"] == "CRASHED"]
    assert len(crashed) == 1
    detected_s = crashed[0]["unix"] - killed_unix
    print(f"killed run {held['parent_run']}: Crashed {detected_s:.0f} s after the SIGKILL")
    assert 0 < detected_s < crash_after_s + 60  # heartbeat window plus the trigger's sweep
