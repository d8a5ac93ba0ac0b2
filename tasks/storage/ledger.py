"""The nightly ledger: one record per (nightly flow run, source run), written exactly once.

Layout under the store root (beside `runs/` and `stages/`):

    nightly/<nightly flow run id>/<source run id>.json   the outcome of one source run's rerun
    nightly/<nightly flow run id>/summary.json           every source run once, written last

A child flow run that is retried after a crash (its worker died) finds the record of an attempt
that got as far as writing it and returns it instead of recording again; records are created
with a hard link from a complete temporary file, so a reader never sees half a record and two
racing writers (a worker thought dead that was not) leave exactly one. The rerun's run id is
derived from the same pair, so a retried attempt rewrites the same run rather than leaving a
second one beside it.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import socket
from pathlib import Path
from typing import Any

from ivmp_core.errors import InputError
from tasks.storage.store import Store, StoreError, validate_run_id, write_json_atomic

LEDGER_DIR = "nightly"
SUMMARY_FILE = "summary.json"


def rerun_run_id(nightly_id: str, started_stamp: str, source_run: str) -> str:
    """The run id of `source_run`'s rerun in nightly flow run `nightly_id`: the nightly's start
    (`YYYYmmdd-HHMMSS`, UTC, so run ids still sort by time) and a hash of the pair."""
    digest = hashlib.sha256(f"{nightly_id}/{source_run}".encode()).hexdigest()[:6]
    return validate_run_id(f"{started_stamp}-{digest}")


def check_store(store_root: str) -> Store:
    """The store at `store_root`, or InputError naming the host when this machine cannot see it
    (a share not mounted, a path that differs between machines)."""
    root = Path(store_root)
    if not root.is_absolute() or not (root / "runs").is_dir():
        raise InputError(
            f"store {store_root} is not reachable from {socket.gethostname()} (no runs/ folder"
            " there): mount the shared store at the same path on every worker"
        )
    return Store(root)


class NightlyLedger:
    """The records of one nightly flow run in `store`."""

    def __init__(self, store: Store, nightly_id: str) -> None:
        self.store = store
        self.nightly_id = validate_run_id(nightly_id)
        self.dir = store.root / LEDGER_DIR / self.nightly_id

    def _path(self, source_run: str) -> Path:
        return self.dir / f"{validate_run_id(source_run)}.json"

    def read(self, source_run: str) -> dict[str, Any] | None:
        """The record of `source_run`, or None when none was written."""
        path = self._path(source_run)
        try:
            return dict(json.loads(path.read_text()))
        except FileNotFoundError:
            return None
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError, ValueError):
            raise StoreError(f"{path}: nightly record unreadable (not a JSON object)") from None

    def record(self, source_run: str, row: dict[str, Any]) -> tuple[dict[str, Any], bool]:
        """Write `row` as the record of `source_run` unless one exists.

        Returns (the stored record, whether this call wrote it)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        final = self._path(source_run)
        tmp = final.with_name(f".{final.name}.{secrets.token_hex(4)}.tmp")
        with tmp.open("w") as f:
            json.dump(row, f, indent=2, sort_keys=True, default=str)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, final)  # atomic create-if-absent, also on NFS
            wrote = True
        except FileExistsError:
            wrote = False
        finally:
            tmp.unlink(missing_ok=True)
        stored = self.read(source_run)
        assert stored is not None
        return stored, wrote

    def records(self) -> dict[str, dict[str, Any]]:
        """Every record written so far, by source run id."""
        if not self.dir.is_dir():
            return {}
        out = {}
        for path in sorted(self.dir.glob("*.json")):
            if path.name != SUMMARY_FILE:
                rec = self.read(path.stem)
                if rec is not None:
                    out[path.stem] = rec
        return out

    def write_summary(self, summary: dict[str, Any]) -> Path:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / SUMMARY_FILE
        write_json_atomic(path, summary, sort_keys=False)
        return path
