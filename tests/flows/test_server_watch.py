"""A run whose Prefect server goes away ends within seconds, recorded as interrupted."""

from __future__ import annotations

import http.server
import socket
import threading
import time

from flows.pipeline_flow import new_run_record, record_server_lost
from flows.pipelines import pipeline_steps
from flows.run_config import config_model
from flows.server_watch import EXIT_SERVER_LOST, ServerWatch, refused
from tasks.storage.store import Store


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_refused_only_when_nothing_listens():
    assert refused(f"http://127.0.0.1:{_free_port()}/api")
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        # Any answer (here a 404 for /api/health) means a server is there.
        assert not refused(f"http://127.0.0.1:{server.server_address[1]}/api")
    finally:
        server.shutdown()
    # A listener that never answers (a loaded server) is not counted as gone.
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        assert not refused(f"http://127.0.0.1:{silent.getsockname()[1]}/api", timeout_s=0.3)


def test_the_watch_exits_after_consecutive_refusals_only(capsys):
    answers = iter([True, False, True, True, False, True, True, True] + [True] * 20)
    exits: list[int] = []
    lost = threading.Event()

    def on_lost() -> str:
        lost.set()
        return "server gone; finished stages are kept"

    with ServerWatch(
        "http://x/api",
        on_lost,
        period_s=0.01,
        misses=3,
        probe=lambda url: next(answers),
        exit_process=exits.append,
    ):
        assert lost.wait(5)
        time.sleep(0.05)
    assert exits == [EXIT_SERVER_LOST]
    assert capsys.readouterr().err == "ivmp: error: server gone; finished stages are kept\n"


def test_a_stopped_watch_never_exits():
    exits: list[int] = []
    with ServerWatch(
        "u", lambda: "x", period_s=0.01, probe=lambda u: True, exit_process=exits.append
    ):
        pass
    time.sleep(0.1)
    assert exits == []


def test_the_run_is_recorded_interrupted_with_the_rerun_that_finishes_it(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:1/api")
    store = Store(tmp_path)
    steps = pipeline_steps("points")
    record = new_run_record("r1", "points", config_model("points")(), {})
    record["stages"]["points"] = {
        "key": "0" * 20,
        "dir": str(tmp_path),
        "cached": False,
        "seconds": 1,
    }
    line = record_server_lost(store, "r1", record, steps, threading.Lock())
    assert store.read_run("r1")["status"] == "interrupted"
    assert "1 finished stages are kept" in line
    assert line.endswith("`ivmp rerun r1 --from flatness`") and "\n" not in line


def test_a_server_gone_before_the_run_started_is_one_line_exit_2(monkeypatch, capsys):
    from flows import cli
    from flows.cli import runs

    def verb(args):
        raise RuntimeError("Failed to reach API at http://127.0.0.1:4391/api/")

    monkeypatch.setattr(runs, "run", verb)
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4391/api")
    assert cli.main(["runs"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ivmp: error: the Prefect server at http://127.0.0.1:4391/api stopped")
    assert err.count("\n") == 1 and "internal error" not in err
