"""PostgreSQL as the Prefect server's database (the production set-up), on a real PostgreSQL server.

Starts a throw-away PostgreSQL cluster on 127.0.0.1, starts the IVMP-managed Prefect server on it
through PREFECT_SERVER_DATABASE_CONNECTION_URL, runs a stored flatness run, and reads the task
runs back from PostgreSQL itself.
"""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PG_BIN_DIRS = sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True)


def _pg(tool: str) -> str:
    for d in PG_BIN_DIRS:
        if (d / tool).is_file():
            return str(d / tool)
    found = shutil.which(tool)
    if not found:
        pytest.fail(
            f"PostgreSQL tool {tool} not installed (.ci/run installs the postgresql package)"
        )
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def postgres(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    # Outside pytest's private tmp tree: the postgres user must be able to reach it.
    base = Path(tempfile.mkdtemp(prefix="ivmp-pg-"))
    base.chmod(0o755)
    data, sock = base / "data", base / "sock"
    sock.mkdir()
    port = _free_port()
    # initdb refuses to run as root: run the cluster as the postgres system user when we are root.
    as_user: list[str] = []
    if os.geteuid() == 0:
        user = pwd.getpwnam("postgres")
        for p in (base, sock):
            os.chown(p, user.pw_uid, user.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]

    def run(*cmd: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*as_user, *cmd], check=True, capture_output=True, text=True, timeout=120
        )

    run(_pg("initdb"), "-D", str(data), "-A", "trust", "-U", "ivmp", "--no-sync")
    run(
        _pg("pg_ctl"),
        "-D",
        str(data),
        "-l",
        str(base / "pg.log"),
        "-w",
        "-o",
        f"-p {port} -k {sock} -c listen_addresses=127.0.0.1 -c fsync=off",
        "start",
    )
    try:
        run(_pg("createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "ivmp", "prefect")
        yield f"postgresql+asyncpg://ivmp@127.0.0.1:{port}/prefect"
    finally:
        subprocess.run(
            [*as_user, _pg("pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"],
            capture_output=True,
            timeout=60,
        )
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.server
def test_prefect_on_postgres_records_every_task_run(postgres: str, tmp_path: Path) -> None:
    from tests.flows.ivmp_process import two_plane_points

    env = {
        **os.environ,
        "IVMP_HOME": str(tmp_path / "home"),
        "IVMP_PREFECT_PORT": str(_free_port()),
        "IVMP_STORE": str(tmp_path / "store"),
        "PREFECT_SERVER_DATABASE_CONNECTION_URL": postgres,
    }
    env.pop("PREFECT_API_URL", None)
    cli = [sys.executable, "-m", "flows.cli"]
    started = subprocess.run(
        [*cli, "server", "start"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=240
    )
    assert started.returncode == 0, started.stderr
    assert "postgresql+asyncpg://" in started.stdout
    try:
        pts = two_plane_points(tmp_path / "p.csv")
        out = subprocess.run(
            [*cli, "flatness", str(pts), "--store", "--json"],
            env=env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert out.returncode == 0, out.stderr
        port = postgres.rsplit(":", 1)[1].split("/")[0]
        query = (
            "select tr.name from task_run tr join flow_run fr on tr.flow_run_id = fr.id "
            "where tr.state_type = 'COMPLETED' and fr.state_type = 'COMPLETED' order by tr.name"
        )

        def psql(sql: str) -> str:
            args = ["-h", "127.0.0.1", "-p", port, "-U", "ivmp", "-d", "prefect", "-At", "-c", sql]
            return subprocess.run(
                [_pg("psql"), *args], capture_output=True, text=True, timeout=60, check=True
            ).stdout

        names = psql(query).split()
        assert sorted({n.split("-")[0] for n in names}) == ["flatness", "points", "report"], names
        artifacts = psql("select key, data from artifact")
        assert "ivmp-report" in artifacts and "report.html" in artifacts
        assert not (tmp_path / "home" / "prefect" / "prefect.db").exists()  # nothing went to SQLite
    finally:
        subprocess.run([*cli, "server", "stop"], env=env, cwd=ROOT, capture_output=True, timeout=60)
