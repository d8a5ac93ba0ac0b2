"""A corrupt Prefect database is named with the way out, and `ivmp server reset` takes it."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from flows import server
from flows.server_database import database_problem, sqlite_path


def _database(path: Path) -> Path:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE runs (id INTEGER PRIMARY KEY, name TEXT)")
    con.executemany("INSERT INTO runs (name) VALUES (?)", [("x" * 200,)] * 2000)
    con.execute("CREATE INDEX by_name ON runs (name)")
    con.commit()
    con.close()
    return path


def test_sqlite_urls_name_their_file() -> None:
    assert sqlite_path("sqlite:/a/prefect.db") == Path("/a/prefect.db")
    assert sqlite_path("sqlite+aiosqlite:////a/prefect.db") == Path("/a/prefect.db")
    assert sqlite_path("postgresql+asyncpg://u@h/db") is None


def test_damage_is_told_from_a_healthy_database(tmp_path: Path) -> None:
    good = _database(tmp_path / "good.db")
    assert database_problem(good) is None
    assert database_problem(tmp_path / "absent.db") is None
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"\x00" * 5000)
    assert "header" in database_problem(garbage, deep=False)  # type: ignore[operator]
    damaged = _database(tmp_path / "damaged.db")
    data = bytearray(damaged.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 8192] = b"\xff" * 8192  # pages overwritten
    damaged.write_bytes(bytes(data))
    assert database_problem(damaged, deep=False) is None  # the header is intact
    assert database_problem(damaged) is not None


def test_a_start_on_a_corrupt_database_is_one_line_and_reset_moves_it_aside(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from flows import cli

    monkeypatch.setenv("IVMP_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.delenv("PREFECT_SERVER_DATABASE_CONNECTION_URL", raising=False)
    monkeypatch.setenv("IVMP_PREFECT_PORT", "1")  # nothing answers there
    db = server.prefect_home() / "prefect.db"
    db.parent.mkdir(parents=True)
    db.write_bytes(b"not a database at all" * 100)
    assert cli.main(["server", "start"]) == 2
    err = capsys.readouterr().err
    assert f"the Prefect database {db} is corrupt" in err and "`ivmp server reset`" in err
    assert err.count("\n") == 1
    assert cli.main(["server", "reset"]) == 0
    out = capsys.readouterr().out
    assert not db.exists() and len(list(db.parent.glob("prefect.db.corrupt-*"))) == 1
    assert "moved to" in out
    # A healthy database is not reset.
    _database(db)
    assert cli.main(["server", "reset"]) == 2
    assert "is not corrupt; nothing moved" in capsys.readouterr().err and db.exists()
