"""The `ivmp` CLI end to end, in subprocesses, against a real Prefect server (contracts 1, 3-6)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.flows.ivmp_process import ROOT, _record, _run, ivmp, two_plane_points

VERBS = ("flatness", "demo", "rerun", "audit", "sweep", "extract", "calibrate", "server", "sim")


def test_help_lists_every_verb() -> None:
    out = ivmp("--help")
    assert out.returncode == 0
    for verb in VERBS:
        assert verb in out.stdout


def test_flatness_json_matches_known_minimum_zone(tmp_path: Path) -> None:
    pts = two_plane_points(tmp_path / "p.csv")
    out = ivmp("flatness", str(pts), "--method", "all", "--json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["n_points"] == 206
    assert res["flatness_mm"] == pytest.approx(0.5, abs=1e-9)
    assert abs(res["de_pso_flatness_mm"] - 0.5) < 1e-6
    assert res["lsq_flatness_mm"] >= res["flatness_mm"] - 1e-12
    assert np.allclose(np.abs(res["normal"]), [0, 0, 1], atol=1e-9)
    assert res["max_dev_mm"] - res["min_dev_mm"] == pytest.approx(0.5, abs=1e-9)
    assert {"rms_mm", "lsq_flatness_mm"} <= set(res)


def _bad(tmp_path: Path, kind: str) -> list[str]:
    p = tmp_path / "bad.csv"
    good = "x,y,z\n0,0,0\n1,0,0\n0,1,0\n1,1,1\n"
    content = {
        "missing_column": "x,y\n0,0\n1,0\n0,1\n1,1\n",
        "non_numeric": "x,y,z\n0,0,0\n1,0,abc\n0,1,0\n1,1,1\n",
        "nan": "x,y,z\n0,0,0\n1,0,nan\n0,1,0\n1,1,1\n",
        "inf": "x,y,z\n0,0,0\n1,0,inf\n0,1,0\n1,1,1\n",
        "too_few": "x,y,z\n0,0,0\n1,0,0\n0,1,0\n",
        "collinear": "x,y,z\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n",
        "coincident": "x,y,z\n1,1,1\n1,1,1\n1,1,1\n1,1,1\n",
        "empty": "",
    }
    if kind == "missing_file":
        return ["flatness", str(tmp_path / "nope.csv")]
    if kind == "unknown_key":
        p.write_text(good)
        return ["flatness", str(p), "--set", "flatness.de_pso.populaton=3"]
    if kind == "wrong_type":
        p.write_text(good)
        return ["flatness", str(p), "--set", "flatness.de_pso.population=many"]
    p.write_text(content[kind])
    return ["flatness", str(p)]


@pytest.mark.parametrize(
    ("kind", "words"),
    [
        ("missing_column", "missing column 'z'"),
        ("non_numeric", "non-numeric"),
        ("nan", "row"),
        ("inf", "row"),
        ("too_few", "4"),
        ("collinear", "collinear"),
        ("coincident", "coincide"),
        ("empty", "empty"),
        ("missing_file", "not found"),
        ("unknown_key", "populaton"),
        ("wrong_type", "population"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(tmp_path: Path, kind: str, words: str) -> None:
    out = ivmp(*_bad(tmp_path, kind))
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert words.lower() in lines[0].lower(), lines[0]


@pytest.fixture
def store_env(prefect_server: dict[str, str], tmp_path: Path) -> dict[str, str]:
    return {**prefect_server, "IVMP_STORE": str(tmp_path / "store")}


@pytest.mark.server
def test_store_cache_rerun_audit_across_processes(
    store_env: dict[str, str], tmp_path: Path
) -> None:
    pts = two_plane_points(tmp_path / "p.csv")
    first = _run(store_env, "flatness", str(pts), "--store")
    rec1 = _record(store_env, first["run_id"])
    assert first["flatness_mm"] == pytest.approx(0.5, abs=1e-9)
    assert {n: s["cached"] for n, s in rec1["stages"].items()} == {
        "points": False,
        "flatness": False,
        "report": False,
    }
    assert rec1["status"] == "complete" and rec1["software"]["package"]

    second = _run(store_env, "flatness", str(pts), "--store")
    rec2 = _record(store_env, second["run_id"])
    assert second["run_id"] != first["run_id"]
    # Every stage is reused but the report, which names its run (keyed by the run id).
    assert {n: s["cached"] for n, s in rec2["stages"].items()} == {
        "points": True,
        "flatness": True,
        "report": False,
    }
    assert rec2["stages"]["flatness"]["key"] == rec1["stages"]["flatness"]["key"]

    assert ivmp("audit", first["run_id"], env=store_env).returncode == 0

    forced = _run(store_env, "flatness", str(pts), "--store", "--refresh")
    rec_forced = _record(store_env, forced["run_id"])
    assert not any(s["cached"] for s in rec_forced["stages"].values())
    assert rec_forced["stages"]["flatness"]["key"] == rec1["stages"]["flatness"]["key"]
    assert ivmp("audit", forced["run_id"], env=store_env).returncode == 0

    rerun = _run(
        store_env,
        "rerun",
        first["run_id"],
        "--from",
        "flatness",
        "--set",
        "flatness.de_pso.population=20",
        "--set",
        "flatness.method=all",
    )
    rec3 = _record(store_env, rerun["run_id"])
    assert rec3["parent_run"] == first["run_id"]
    assert rec3["stages"]["points"] == {
        **rec1["stages"]["points"],
        "cached": True,
        "seconds": rec3["stages"]["points"]["seconds"],
    }
    assert (
        rec3["stages"]["flatness"]["cached"] is False
        and rec3["stages"]["report"]["cached"] is False
    )
    assert rec3["stages"]["flatness"]["key"] != rec1["stages"]["flatness"]["key"]
    assert rec3["config"]["flatness"]["de_pso"]["population"] == 20
    assert abs(rerun["de_pso_flatness_mm"] - 0.5) < 1e-6
    manifest = json.loads(Path(rec3["stages"]["flatness"]["dir"], "manifest.json").read_text())
    assert manifest["parameters"]["de_pso"]["population"] == 20
    assert manifest["inputs"] == {"points": rec1["stages"]["points"]["key"]}
    assert ivmp("audit", rerun["run_id"], env=store_env).returncode == 0

    # Tamper with a stored table: audit names it, and the next run recomputes (damaged = miss).
    dev = Path(rec1["stages"]["flatness"]["dir"]) / "deviations.parquet"
    dev.write_bytes(dev.read_bytes()[:-10] + b"0123456789")
    audit = ivmp("audit", first["run_id"], env=store_env)
    assert (
        audit.returncode != 0
        and "deviations.parquet" in audit.stdout
        and "modified" in audit.stdout
    )
    third = _run(store_env, "flatness", str(pts), "--store")
    rec4 = _record(store_env, third["run_id"])
    assert (
        rec4["stages"]["points"]["cached"] is True and rec4["stages"]["flatness"]["cached"] is False
    )
    assert ivmp("audit", third["run_id"], env=store_env).returncode == 0


@pytest.mark.server
def test_audit_detects_removed_file_and_tampered_lineage(
    store_env: dict[str, str], tmp_path: Path
) -> None:
    pts = two_plane_points(tmp_path / "p.csv", gap_mm=0.25, seed=3)
    run = _run(store_env, "flatness", str(pts), "--store")
    rec = _record(store_env, run["run_id"])
    summary = Path(rec["stages"]["flatness"]["dir"]) / "summary.json"
    summary.unlink()
    out = ivmp("audit", run["run_id"], env=store_env)
    assert out.returncode != 0 and "summary.json: missing" in out.stdout
    # Lineage: point the run at another flatness key -> reported.
    rec["stages"]["points"]["key"] = "0" * 20
    (Path(store_env["IVMP_STORE"]) / "runs" / run["run_id"] / "run.json").write_text(
        json.dumps(rec)
    )
    out = ivmp("audit", run["run_id"], env=store_env)
    assert out.returncode != 0 and "points" in out.stdout


@pytest.mark.server
def test_rerun_errors_are_one_line(store_env: dict[str, str], tmp_path: Path) -> None:
    run = _run(store_env, "flatness", str(two_plane_points(tmp_path / "p.csv")), "--store")
    for args, words in [
        (("rerun", run["run_id"], "--from", "bogus"), "unknown stage"),
        (("rerun", "../etc", "--from", "flatness"), "invalid run id"),
        (("rerun", "nope", "--from", "flatness"), "not found"),
        (
            ("rerun", run["run_id"], "--from", "flatness", "--set", "flatness.de_pso.F=x"),
            "flatness.de_pso.f",
        ),
        (("audit", "nope"), "not found"),
    ]:
        out = ivmp(*args, env=store_env)
        assert out.returncode == 2, (args, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1 and words in out.stderr.lower(), out.stderr


@pytest.mark.server
def test_sweep_writes_one_row_per_setting(store_env: dict[str, str], tmp_path: Path) -> None:
    run = _run(store_env, "flatness", str(two_plane_points(tmp_path / "p.csv")), "--store")
    grid = tmp_path / "grid.toml"
    grid.write_text("[grid]\npopulation = [20, 30]\nseed = [0, 1]\n[base]\ngenerations = 150\n")
    out = _run(store_env, "sweep", run["run_id"], "--grid", str(grid))
    rows = out["rows"]
    assert len(rows) == 4
    assert [(r["population"], r["seed"]) for r in rows] == [(20, 0), (20, 1), (30, 0), (30, 1)]
    for r in rows:
        assert r["exact_flatness_mm"] == pytest.approx(0.5, abs=1e-9)
        assert r["error_mm"] == pytest.approx(r["de_pso_flatness_mm"] - r["exact_flatness_mm"])
        assert r["error_mm"] >= -1e-12 and r["generations"] == 150 and r["seconds"] > 0
    df = pd.read_parquet(out["results"])
    assert len(df) == 4
    assert ivmp("audit", out["run_id"], env=store_env).returncode == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\npopulaton = [1]\n")
    res = ivmp("sweep", run["run_id"], "--grid", str(bad), env=store_env)
    assert res.returncode == 2 and "populaton" in res.stderr


@pytest.mark.server
def test_sweep_on_a_dask_cluster(
    store_env: dict[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`--runner dask --address`: the settings run on a real (local) Dask scheduler and workers."""
    import distributed

    # Workers report their task runs to the same Prefect server (as a real cluster must).
    state = json.loads((Path(store_env["IVMP_HOME"]) / "prefect" / "server.json").read_text())
    monkeypatch.setenv("PREFECT_API_URL", state["api_url"])
    run = _run(store_env, "flatness", str(two_plane_points(tmp_path / "p.csv")), "--store")
    grid = tmp_path / "grid.toml"
    grid.write_text("[grid]\nseed = [0, 1, 2]\n[base]\ngenerations = 100\n")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        out = _run(
            store_env,
            "sweep",
            run["run_id"],
            "--grid",
            str(grid),
            "--runner",
            "dask",
            "--address",
            cluster.scheduler_address,
        )
        with distributed.Client(cluster) as client:
            prefixes = client.run_on_scheduler(
                lambda dask_scheduler: list(dask_scheduler.task_prefixes)
            )
    assert [r["seed"] for r in out["rows"]] == [0, 1, 2]
    assert all(abs(r["error_mm"]) < 1e-6 for r in out["rows"])
    # The settings ran on the Dask workers: Dask names a task by its function's name.
    from tasks.stages import sweep as sweep_stage

    assert sweep_stage.SETTING.fn.__name__ in prefixes, prefixes
    # The sweep's flow run is in the managed server, not in a temporary ephemeral one.
    import urllib.request

    req = urllib.request.Request(
        f"{state['api_url']}/flow_runs/filter",
        data=json.dumps({"flows": {"name": {"any_": ["ivmp-sweep"]}}}).encode(),
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=30) as resp:
        runs = json.loads(resp.read())
    assert any(r.get("state_type") == "COMPLETED" for r in runs), runs
    assert ivmp("audit", out["run_id"], env=store_env).returncode == 0


# -- issue 11: the remaining tracebacks, hangs and unsafe signals ------------------------------
@pytest.mark.parametrize("method", ["de-pso", "lsq"])
def test_flatness_text_output_for_every_method(tmp_path: Path, method: str) -> None:
    pts = two_plane_points(tmp_path / "p.csv", n=40)
    out = ivmp("flatness", str(pts), "--method", method, "--set", "flatness.de_pso.generations=200")
    assert out.returncode == 0, out.stderr
    assert "flatness (exact MZ)  0.500000 mm" in out.stdout
    assert ("flatness (DE-PSO)" in out.stdout) == (method == "de-pso")


@pytest.mark.parametrize("value", ["1e200", "1e300"])
def test_huge_coordinates_are_refused_before_any_maths(tmp_path: Path, value: str) -> None:
    p = tmp_path / "big.csv"
    p.write_text(f"x,y,z\n0,0,0\n1000,0,0\n0,1000,0\n1000,1000,{value}\n")
    out = ivmp("flatness", str(p), timeout=60)  # 1e200 made the SVD spin: fails by timeout
    assert out.returncode == 2, out.stderr
    line = out.stderr.strip()
    assert "\n" not in line and "row 4" in line and "1e+09" in line, line


def _parquet(tmp_path: Path, z: object) -> Path:
    p = tmp_path / "p.parquet"
    pd.DataFrame({"x": [0.0, 1, 0, 1], "y": [0.0, 0, 1, 1], "z": z}).to_parquet(p)
    return p


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda t: _parquet(t, ["0", "1", "2", "3"]), "column 'z' has type"),
        (lambda t: _parquet(t, pd.to_datetime(["2020-01-01"] * 4)), "column 'z' has type datetime"),
        (lambda t: _parquet(t, [True, False, True, False]), "column 'z' has type bool"),
        (lambda t: t, "is a directory"),
        (lambda t: _write(t / "u.csv", "X,Y,Z\n0,0,0\n1,0,0\n0,1,0\n1,1,1\n"), "lower-case"),
        (lambda t: _write(t / "s.csv", "x;y;z\n0;0;0\n1;0;0\n0;1;0\n1;1;1\n"), "not ';'"),
        (lambda t: _write(t / "n.csv", "x,y,z\n0,0,0\n1,0,nan\n0,1,0\n1,1,1\n"), "row 2"),
        (lambda t: _write(t / "a.csv", "x,y,z\n0,0,0\n1,0,abc\n0,1,0\n1,1,1\n"), "row 2"),
        (lambda t: _write(t / "b.csv", "x,y,z\n0,0,0\n1,0,-2e9\n0,1,0\n1,1,1\n"), "row 2"),
    ],
)
def test_point_file_messages_name_the_problem(tmp_path: Path, make, words: str) -> None:
    from ivmp_core.errors import InputError
    from tasks.sources.point_files import read_points_file

    with pytest.raises(InputError) as exc:
        read_points_file(make(tmp_path))
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_parquet_with_text_column_is_one_line_exit_2(tmp_path: Path) -> None:
    out = ivmp("flatness", str(_parquet(tmp_path, ["0", "1", "2", "3"])))
    assert out.returncode == 2 and "column 'z' has type" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("key", ["w", "c1", "c2", "tolerance_mm", "init_halfwidth", "F"])
def test_non_finite_and_out_of_range_parameters_are_refused(key: str) -> None:
    from flows.config import ConfigError, load_model
    from flows.run_config import PointsConfig

    for value in ("inf", "-inf", "nan", "1e300"):
        with pytest.raises(ConfigError, match=f"flatness.de_pso.{key}"):
            load_model(PointsConfig, None, [f"flatness.de_pso.{key}={value}"])
    for bad in ("report.figure_dpi=0", "report.figure_dpi=-5", "report.figure_dpi=100000"):
        with pytest.raises(ConfigError, match="figure_dpi"):
            load_model(PointsConfig, None, [bad])


def test_infinite_parameter_on_the_command_line_is_one_line(tmp_path: Path) -> None:
    pts = two_plane_points(tmp_path / "p.csv", n=20)
    out = ivmp("flatness", str(pts), "--method", "de-pso", "--set", "flatness.de_pso.w=inf")
    assert out.returncode == 2 and "flatness.de_pso.w" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_store_that_is_a_file_is_one_line(tmp_path: Path) -> None:
    pts = two_plane_points(tmp_path / "p.csv", n=20)
    blocker = tmp_path / "store.txt"
    blocker.write_text("not a directory")
    for args in (
        ("flatness", str(pts), "--store", str(blocker)),
        ("runs", "--store", str(blocker)),
    ):
        out = ivmp(*args)
        assert out.returncode == 2 and "is a file" in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
    env = {**os.environ, "IVMP_STORE": str(blocker)}
    out = ivmp("runs", env=env)
    assert out.returncode == 2 and "is a file" in out.stderr, out.stderr


def _sweep_parent(store: Path) -> str:
    run = store / "runs" / "r1"
    run.mkdir(parents=True)
    (run / "run.json").write_text(
        json.dumps({"run_id": "r1", "pipeline": "points", "config": {}, "stages": {}})
    )
    return "r1"


@pytest.mark.parametrize(
    ("address", "words"),
    [("tcp://127.0.0.1:1", "no Dask scheduler reachable"), ("notanaddress", "tcp://host:port")],
)
def test_sweep_bad_dask_address_is_one_line_fast_and_records_nothing(
    tmp_path: Path, address: str, words: str
) -> None:
    store = tmp_path / "store"
    grid = tmp_path / "grid.toml"
    grid.write_text("[grid]\nseed = [0, 1]\n")
    env = {**os.environ, "IVMP_STORE": str(store), "IVMP_HOME": str(tmp_path / "home")}
    parent = _sweep_parent(store)
    t0 = time.monotonic()
    out = ivmp(
        "sweep", parent, "--grid", str(grid), "--runner", "dask", "--address", address, env=env
    )
    assert time.monotonic() - t0 < 30  # was ~30 s of connect retries, then a traceback
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], out.stderr
    assert [p.name for p in (store / "runs").iterdir()] == [parent]
    assert not (tmp_path / "home").exists()  # no server was started either


_ORDER_PROBE = textwrap.dedent("""
    import sys, argparse
    import flows.server
    seen = {}
    def fake_use_server(progress=True):
        seen["prefect_imported"] = any(m == "prefect" or m.startswith("prefect.") for m in sys.modules)
        raise SystemExit(0 if not seen["prefect_imported"] else 9)
    flows.server.use_server = fake_use_server
    from flows.cli.sweep import run as sweep_command
    sweep_command(argparse.Namespace(run_id="r1", grid=sys.argv[1], runner="dask",
                                     address=None, json=True))
""")


def test_sweep_with_dask_imports_no_prefect_before_the_server_is_chosen(tmp_path: Path) -> None:
    """Prefect reads its settings on import: imported before `use_server` names the server, the
    sweep's runs went to a temporary ephemeral server."""
    store = tmp_path / "store"
    _sweep_parent(store)
    grid = tmp_path / "grid.toml"
    grid.write_text("[grid]\nseed = [0]\n")
    out = subprocess.run(
        [sys.executable, "-c", _ORDER_PROBE, str(grid)],
        cwd=ROOT,
        env={**os.environ, "IVMP_STORE": str(store)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, (out.returncode, out.stderr)
    from flows.server import client_env

    assert client_env()["PREFECT_SERVER_EPHEMERAL_ENABLED"] == "false"


def test_temporary_dask_cluster_listens_on_loopback_only_without_dashboard() -> None:
    distributed = pytest.importorskip("distributed")
    import psutil

    from flows.sweep_flow import LOCAL_CLUSTER_KWARGS

    kwargs = {**LOCAL_CLUSTER_KWARGS, "n_workers": 0}
    with distributed.LocalCluster(**kwargs) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        # No dashboard pages; what HTTP there is (health, metrics) is on loopback too.
        assert cluster.dashboard_link == "" or "127.0.0.1" in cluster.dashboard_link
        listening = [
            c.laddr
            for c in psutil.Process().net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN
        ]
        assert listening and all(addr.ip in ("127.0.0.1", "::1") for addr in listening), listening


def test_server_stop_never_signals_a_process_that_is_not_its_server(tmp_path: Path) -> None:
    home = tmp_path / "home"
    (home / "prefect").mkdir(parents=True)
    victim = subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True
    )
    try:
        state = {"api_url": "http://127.0.0.1:9/api", "pid": victim.pid, "port": 9, "database": "x"}
        (home / "prefect" / "server.json").write_text(json.dumps(state))
        out = ivmp("server", "stop", env={**os.environ, "IVMP_HOME": str(home)}, timeout=60)
        assert out.returncode == 0, out.stderr
        assert "nothing signalled" in out.stderr and str(victim.pid) in out.stderr
        time.sleep(0.5)
        assert victim.poll() is None, "a foreign process group was signalled"
        assert not (home / "prefect" / "server.json").exists()
    finally:
        victim.kill()
        victim.wait()


_HEALTH_SERVER = textwrap.dedent("""
    import http.server, sys
    class H(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200); self.end_headers(); self.wfile.write(b"true")
        def log_message(self, *a):
            pass
    s = http.server.HTTPServer(("127.0.0.1", 0), H)
    print(s.server_address[1], flush=True)
    s.serve_forever()
""")


def test_foreign_server_on_the_port_is_not_adopted_and_named(tmp_path: Path) -> None:
    """Another checkout's server (here: anything answering /api/health) is not this home's."""
    foreign = subprocess.Popen(
        [sys.executable, "-c", _HEALTH_SERVER], stdout=subprocess.PIPE, text=True
    )
    try:
        assert foreign.stdout is not None
        port = foreign.stdout.readline().strip()
        env = {**os.environ, "IVMP_HOME": str(tmp_path / "home"), "IVMP_PREFECT_PORT": port}
        env.pop("PREFECT_API_URL", None)
        status = ivmp("server", "status", env=env, timeout=60)
        assert status.returncode == 1, status.stdout
        assert f"port {port} is held by pid {foreign.pid}" in status.stdout, status.stdout
        t0 = time.monotonic()
        start = ivmp("server", "start", env=env, timeout=60)
        assert start.returncode == 2 and time.monotonic() - t0 < 30, start.stderr
        lines = start.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pid {foreign.pid}" in lines[0], start.stderr
    finally:
        foreign.kill()
        foreign.wait()
