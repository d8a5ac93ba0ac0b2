"""The managed Prefect server's SQLite database: tell a corrupt one, and move it aside.

A damaged `prefect.db` (a disk that filled up, a copy cut short, a stray write) makes `prefect
server start` exit with code 3 after ~30 s of migrations, and every verb that needs the server
says only "server exited with code 3". The database holds Prefect's run history and artifacts,
never a measurement (those are in the store), so the way out is to move it aside and let the
server create a new one: `ivmp server reset`.
"""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

SQLITE_HEADER = b"SQLite format 3\x00"
SIDE_FILES = ("-wal", "-shm", "-journal")


def sqlite_path(database: str) -> Path | None:
    """The file of a `sqlite:` / `sqlite+aiosqlite:///` database URL, None for another kind."""
    if not database.startswith("sqlite"):
        return None
    rest = database.split(":", 1)[1]
    rest = rest[3:] if rest.startswith("///") else rest
    return Path(rest) if rest else None


def database_problem(path: Path, deep: bool = True) -> str | None:
    """Why the SQLite file at `path` is not a usable database (None: fine, or absent).

    Without `deep` only the header is read (instant); with it SQLite checks its pages too
    (`PRAGMA quick_check`, seconds for a large history).
    """
    if not path.is_file() or path.stat().st_size == 0:
        return None  # the server creates it
    with path.open("rb") as f:
        if f.read(len(SQLITE_HEADER)) != SQLITE_HEADER:
            return "not an SQLite database (its header is wrong)"
    if not deep:
        return None
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5)
        try:
            rows = con.execute("PRAGMA quick_check(1)").fetchall()
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        return f"SQLite cannot read it ({exc})"
    if rows != [("ok",)]:
        return f"SQLite finds it damaged ({rows[0][0]})"
    return None


def corrupt_database_message(path: Path, problem: str) -> str:
    return (
        f"the Prefect database {path} is corrupt: {problem}; `ivmp server reset` moves it aside "
        "and the next start makes an empty one (Prefect's run history is lost, the store's runs "
        "and stages are not)"
    )


def move_aside(path: Path) -> Path | None:
    """Rename the database (and its -wal/-shm/-journal files) to `<name>.corrupt-<stamp>`;
    returns the new path of the database, None when there was none."""
    if not path.exists():
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = path.with_name(f"{path.name}.corrupt-{stamp}")
    for suffix in SIDE_FILES:
        side = path.with_name(path.name + suffix)
        if side.exists():
            side.rename(target.with_name(target.name + suffix))
    path.rename(target)
    return target
