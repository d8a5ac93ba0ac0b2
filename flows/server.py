"""The local Prefect server that the CLI manages: start, stop, status, and auto-start.

Prefect's ephemeral default costs seconds per process and drops task-run records, so every CLI
verb that orchestrates runs against a real server: the one named by PREFECT_API_URL when set,
else a local one that the CLI starts itself (SQLite under the project-local IVMP home, bound to
127.0.0.1, analytics off). PostgreSQL: set PREFECT_SERVER_DATABASE_CONNECTION_URL before
`ivmp server start` (see README).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from flows.server_database import (
    corrupt_database_message,
    database_problem,
    move_aside,
    sqlite_path,
)
from flows.server_identity import describe_port_holder, is_home_server, port_holder, process_info

HOME_ENV = "IVMP_HOME"
PORT_ENV = "IVMP_PREFECT_PORT"
DEFAULT_PORT = 4217
HOST = "127.0.0.1"
START_TIMEOUT_S = 150.0  # a loaded 2-core machine took 70 s to bring SQLite Prefect up


class ServerError(RuntimeError):
    """The Prefect server could not be reached or started; one-line message."""


def ivmp_home() -> Path:
    return Path(os.environ.get(HOME_ENV) or Path.cwd() / ".ivmp").resolve()


def prefect_home() -> Path:
    return ivmp_home() / "prefect"


def state_file() -> Path:
    return prefect_home() / "server.json"


def _port() -> int:
    try:
        return int(os.environ.get(PORT_ENV, DEFAULT_PORT))
    except ValueError:
        raise ServerError(f"{PORT_ENV}={os.environ[PORT_ENV]!r} is not a port number") from None


def client_env() -> dict[str, str]:
    """Prefect settings for this process (and children) that keep all state project-local."""
    home = prefect_home()
    return {
        "PREFECT_HOME": str(home),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_LOCAL_STORAGE_PATH": str(home / "storage"),
        "PREFECT_LOGGING_LEVEL": os.environ.get("PREFECT_LOGGING_LEVEL", "WARNING"),
        # A stage that refuses its input fails its task; Prefect would print the traceback on
        # the console, where the CLI's contract is one line (the run's logs in the API keep it).
        "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL": os.environ.get(
            "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL",
            "DEBUG" if os.environ.get("IVMP_DEBUG") else "CRITICAL",
        ),
        # Never a throwaway ephemeral server: a process without an API URL fails loudly instead
        # of recording its runs in a temporary database.
        "PREFECT_SERVER_EPHEMERAL_ENABLED": "false",
    }


def healthy(api_url: str, timeout_s: float = 2.0) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url.rstrip('/')}/health", timeout=timeout_s) as resp:
            return resp.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


@dataclass(frozen=True)
class ServerInfo:
    api_url: str
    pid: int | None
    managed: bool  # started by the CLI (vs named by PREFECT_API_URL)
    database: str


def _read_state() -> dict[str, object] | None:
    try:
        return json.loads(state_file().read_text())
    except (OSError, json.JSONDecodeError):
        return None


def status() -> ServerInfo | None:
    """The server this project would use, if it is reachable."""
    external = os.environ.get("PREFECT_API_URL")
    if external:
        return ServerInfo(external, None, False, "external") if healthy(external) else None
    # Only this home's server is adopted (never another checkout's on the same port): the
    # process holding the port must be `prefect server start` with this home's PREFECT_HOME.
    port = _port()
    url = f"http://{HOST}:{port}/api"
    if not healthy(url):
        return None
    holder = port_holder(port)
    if holder is None or not is_home_server(holder.pid, port, prefect_home()):
        return None
    state = _read_state() or {}
    if state.get("pid") != holder.pid:  # a state file lost or overwritten by a racing start
        state = {**state, "api_url": url, "pid": holder.pid, "port": port}
        state.setdefault("database", "unknown")
        state_file().write_text(json.dumps(state, indent=2))
    return ServerInfo(url, holder.pid, True, str(state.get("database", "unknown")))


def foreign_server_note() -> str | None:
    """What holds this home's port when it is not this home's server (None: port free/ours)."""
    port = _port()
    if os.environ.get("PREFECT_API_URL") or not _port_in_use(port) or status() is not None:
        return None
    return f"port {port} is held by {describe_port_holder(port)}"


def _port_in_use(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex((HOST, port)) == 0


def start(progress: bool = True, ui: bool = True) -> ServerInfo:
    """Start the project-local server in the background (or return the running one).

    With `ui` the server also serves the Prefect web UI (on 127.0.0.1 like the API): where
    nightly runs, sweeps and the report artifacts are watched.
    """
    return launch(progress, ui).wait()


@dataclass(frozen=True)
class PendingServer:
    """A server being started: its API URL is known at once, `wait()` returns when it answers."""

    api_url: str
    wait: Callable[[], ServerInfo]


def launch(progress: bool = True, ui: bool = True) -> PendingServer:
    """Like `start`, but return as soon as the server process is started (see `PendingServer`)."""
    if (info := status()) is not None:
        return PendingServer(info.api_url, lambda: info)
    if os.environ.get("PREFECT_API_URL"):
        raise ServerError(f"PREFECT_API_URL={os.environ['PREFECT_API_URL']} is not reachable")
    if (note := foreign_server_note()) is not None:
        raise ServerError(
            f"{note}, not this home's Prefect server ({prefect_home()}); stop it or set "
            f"{PORT_ENV} to a free port"
        )
    home = prefect_home()
    home.mkdir(parents=True, exist_ok=True)
    port = _port()
    url = f"http://{HOST}:{port}/api"
    env = {**os.environ, **client_env()}
    env.pop("PREFECT_API_URL", None)
    # The UI's pages call the API at this URL; unset, it would be Prefect's default port.
    env["PREFECT_UI_API_URL"] = url
    # No "Join the Community" sign-up dialog over the first page, no upgrade banners: a
    # metrology user opens the UI to see runs (Prefect >= 3.6 setting, default true).
    env.setdefault("PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT", "false")
    database = env.get("PREFECT_SERVER_DATABASE_CONNECTION_URL") or f"sqlite:{home / 'prefect.db'}"
    _refuse_corrupt_database(database, deep=False)  # instant; the deep check when it fails
    log = (home / "server.log").open("ab")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "prefect",
            "server",
            "start",
            "--host",
            HOST,
            "--port",
            str(port),
            "--analytics-off",
            *([] if ui else ["--no-ui"]),
        ],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    if progress:
        print(
            f"starting Prefect server on {url} (state in {home}) ...", file=sys.stderr, flush=True
        )
    return PendingServer(url, lambda: _wait_started(proc, url, home, database, ui))


def _wait_started(
    proc: subprocess.Popen[bytes], url: str, home: Path, database: str, ui: bool
) -> ServerInfo:
    port = _port()
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            _refuse_corrupt_database(database, deep=True)
            held = (
                f"; port {port} is held by {describe_port_holder(port)}"
                if _port_in_use(port)
                else ""
            )
            raise ServerError(
                f"Prefect server exited with code {proc.returncode}{held}; see {home / 'server.log'}"
            )
        if healthy(url, timeout_s=1.0) and is_home_server(proc.pid, port, home):
            state = {
                "api_url": url,
                "pid": proc.pid,
                "port": port,
                "database": _redact(database),
                "ui": ui,
                "started_unix": time.time(),
            }
            state_file().write_text(json.dumps(state, indent=2))
            return ServerInfo(url, proc.pid, True, str(state["database"]))
        time.sleep(0.25)
    proc.terminate()
    raise ServerError(
        f"Prefect server did not answer within {START_TIMEOUT_S:.0f} s; see {home / 'server.log'}"
    )


def _refuse_corrupt_database(database: str, deep: bool) -> None:
    path = sqlite_path(database)
    if path is not None and (problem := database_problem(path, deep=deep)) is not None:
        raise ServerError(corrupt_database_message(path, problem))


def reset() -> str:
    """`ivmp server reset`: stop the server and move its corrupt SQLite database aside."""
    database = os.environ.get("PREFECT_SERVER_DATABASE_CONNECTION_URL") or (
        f"sqlite:{prefect_home() / 'prefect.db'}"
    )
    path = sqlite_path(database)
    if path is None:
        raise ServerError(
            "server reset handles the managed SQLite database only, not " + _redact(database)
        )
    if not path.exists():
        return f"no Prefect database at {path}: nothing to reset"
    problem = database_problem(path)
    if problem is None:
        raise ServerError(
            f"the Prefect database {path} is not corrupt; nothing moved (to start a new history "
            "anyway: `ivmp server stop` and move the file aside)"
        )
    stop()
    moved = move_aside(path)
    return (
        f"Prefect database {path} ({problem}) moved to {moved}; `ivmp server start` makes a new one"
    )


def _redact(url: str) -> str:
    # Never write a database password into a state file or a report.
    if "@" in url and "://" in url:
        scheme, rest = url.split("://", 1)
        return f"{scheme}://***@{rest.split('@', 1)[1]}"
    return url


def stop() -> bool:
    """Stop the project-local server started by the CLI; True if one was running.

    Signals only a process group that the CLI created for this home's server: a stale state
    file whose pid now belongs to another process is removed and nothing is signalled.
    """
    state = _read_state()
    if not state:
        return False
    try:
        pid, port = int(str(state["pid"])), int(str(state.get("port", _port())))
    except (KeyError, ValueError):
        state_file().unlink(missing_ok=True)
        return False
    if not is_home_server(pid, port, prefect_home()):
        info = process_info(pid)
        if info is not None:
            print(
                f"stale {state_file()}: pid {pid} is not this home's Prefect server "
                f"({info.describe()}); nothing signalled",
                file=sys.stderr,
            )
        state_file().unlink(missing_ok=True)
        return False
    try:
        os.killpg(pid, signal.SIGTERM)
    except (ProcessLookupError, PermissionError):
        state_file().unlink(missing_ok=True)
        return False
    for _ in range(100):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        if is_home_server(pid, port, prefect_home()):  # still the same process, still ours
            os.killpg(pid, signal.SIGKILL)
    state_file().unlink(missing_ok=True)
    return True


def ui_enabled() -> bool:
    """Whether the server in use serves the web UI (an external server is assumed to)."""
    state = _read_state()
    if state is None or state.get("api_url") != os.environ.get("PREFECT_API_URL"):
        return True
    return bool(state.get("ui", False))  # state files written before the UI default had none


def flow_run_link() -> dict[str, str | None]:
    """The current Prefect flow run's id and its page in the UI (call inside a flow)."""
    from prefect.runtime import flow_run

    run_id = flow_run.get_id()
    if run_id is None:
        return {"id": None, "url": "not a Prefect flow run"}
    if not ui_enabled():
        return {"id": run_id, "url": f"(UI off: `ivmp server start` without --no-ui) {run_id}"}
    api = os.environ.get("PREFECT_API_URL", "")
    if api.rstrip("/").endswith("/api"):
        # A self-hosted server (Prefect 3.9): the current UI's route; Prefect's own
        # `flow_run.ui_url` names a path that only the old UI ever had.
        return {"id": run_id, "url": f"{api.rstrip('/')[:-4]}/v2/runs/flow-run/{run_id}"}
    return {"id": run_id, "url": flow_run.get_flow_run_ui_url()}


def use_server(progress: bool = True) -> ServerInfo:
    """Point this process at a reachable server, starting the local one if needed.

    Must run before Prefect is imported: Prefect reads its settings from the environment.
    """
    return use_server_soon(progress).wait()


def use_server_soon(progress: bool = True) -> PendingServer:
    """`use_server` without the wait: the server starts and this process points at its URL at
    once; call `.wait()` before the first flow. What runs between the two (imports, config,
    about 5 s of a demo's start) overlaps the server's own start (~10 s)."""
    pending = launch(progress=progress)
    # Prefect creates its home without parents and only warns when it cannot (a fresh
    # checkout with an external or already running server has no .ivmp yet).
    prefect_home().mkdir(parents=True, exist_ok=True)
    os.environ.update(client_env())
    os.environ["PREFECT_API_URL"] = pending.api_url
    return pending


def ui_note(api_url: str) -> str:
    state = _read_state()
    if state and state.get("api_url") == api_url and not state.get("ui", False):
        return "UI off: `ivmp server stop`, then start without --no-ui"
    return f"UI {api_url.rstrip('/').removesuffix('/api')}/v2/runs"
