"""The stage store: content-keyed stage directories, manifests, runs. The cache *is* the store.

Layout under the store root (see README "Store layout"):

    stages/<stage>/<key>/            one completed stage: tables, files, manifest.json (written last)
    stages/<stage>/.tmp-<key>-...    a stage being written (never looks complete: no manifest)
    stages/<stage>/.partial-<key>/   a resumable stage in progress (acquisition)
    stages/<stage>/.damaged-<key>-*  a damaged directory moved aside by a recomputation
    stages/<stage>/.rejected-<key>-* a recomputation whose content differs from what the key names
    runs/<run_id>/run.json           one run: resolved config, versions, stage references
    locks/<stage>-<key>.lock         per-key locks, so concurrent runs never corrupt a stage

Only this module knows paths and Parquet. A stage key is a hash of stage name, stage version,
parameters and input keys; the same key names the directory, so variants live side by side.

A key must always name the same content:

- Outside inputs (files a stage reads from outside the store: a point file, replayed images, a
  calibration JSON) are read through `StageWriter.read_outside`, which hashes the bytes it
  returns and compares them with the sha256 the key records (declared by the stage, see
  `tasks.stage`); the manifest keeps every read-hash under `outside_inputs` for `ivmp audit`.
- When a stage is recomputed under a key that already has a directory (a forced refresh, or a
  damaged directory), the new files are compared with the stored ones: equal content (columns
  and JSON keys that measure wall-clock time excepted, and the files a stage declares volatile
  in `StageSpec.volatile_files`, such as a device log) keeps the stored directory, a damaged one
  is moved aside as `.damaged-*`; different content is refused (`StoreError`) and the new files
  are left in `.rejected-*` for inspection - non-determinism or a changed input, never silently
  a replacement.

The write protocol (per-key locks, atomic stage writes, manifests, run records, recomputation
checks) is one set of invariants kept in one module of ~480 lines; the stage files
(`stage_files`) and the write errors (`store_write_errors`) are already their own modules.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import shutil
import subprocess
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from filelock import FileLock

from tasks.storage.schemas import TABLES, SchemaError, TableSchema
from tasks.storage.stage_files import (
    MANIFEST,
    OutsideInput,
    RunRecordError,
    StageWriter,
    StoreError,
    canonical_json,
    content_differences,
    sha256_file,
    verify_stage_dir,
)
from tasks.storage.store_write_errors import store_write_error

RUN_FILE = "run.json"
STORE_ENV = "IVMP_STORE"
KEY_HEX_CHARS = 20
_RUN_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
_STAGE_RE = re.compile(r"^[a-z][a-z0-9_]{0,39}$")
_KEY_RE = re.compile(rf"^[0-9a-f]{{{KEY_HEX_CHARS}}}$")


@dataclass(frozen=True)
class StageRef:
    """Small reference to a completed stage directory; what tasks pass to each other."""

    stage: str
    key: str
    dir: str


def default_root() -> Path:
    return Path(os.environ.get(STORE_ENV) or Path.cwd() / "artifacts")


def stage_key(
    stage: str, version: int, params: Mapping[str, Any], inputs: Mapping[str, str]
) -> str:
    """Content key of a stage: stage name + stage version + parameters + input content keys."""
    payload = canonical_json(
        {"stage": stage, "version": version, "params": dict(params), "inputs": dict(inputs)}
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:KEY_HEX_CHARS]


def validate_key(key: object) -> str:
    """A stage key as stored in run.json: exactly KEY_HEX_CHARS lower-case hex digits."""
    if not isinstance(key, str) or not _KEY_RE.fullmatch(key):
        raise StoreError(f"invalid stage key {key!r}: expected {KEY_HEX_CHARS} hex digits")
    return key


@lru_cache(maxsize=1)
def code_version() -> dict[str, Any]:
    """Package version + git sha + dirty flag of the source tree (git facts None outside a checkout)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg = version("ivmp")
    except PackageNotFoundError:
        pkg = "0+unknown"
    src = Path(__file__).resolve().parents[2]
    sha: str | None = None
    dirty: bool | None = None
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=src,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=src,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
        dirty = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {"package": pkg, "git_sha": sha, "dirty": dirty}


def validate_run_id(run_id: str) -> str:
    if not _RUN_ID_RE.fullmatch(run_id) or ".." in run_id:
        raise StoreError(f"invalid run id {run_id!r}: use letters, digits, '.', '_' or '-' only")
    return run_id


def validate_stage_name(stage: str) -> str:
    if not _STAGE_RE.fullmatch(stage):
        raise StoreError(f"invalid stage name {stage!r}")
    return stage


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, obj: Any, sort_keys: bool = True) -> None:
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with tmp.open("w") as f:
            json.dump(obj, f, indent=2, sort_keys=sort_keys, default=str, allow_nan=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk must not leave a half-written file
        raise


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    """The stage store rooted at `root`."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = Path(root) if root is not None else default_root()
        if self.root.exists() and not self.root.is_dir():
            raise StoreError(f"store {self.root}: is a file, not a directory")

    # -- paths ---------------------------------------------------------------------------------
    def stage_dir(self, stage: str, key: str) -> Path:
        return self.root / "stages" / validate_stage_name(stage) / key

    def run_dir(self, run_id: str) -> Path:
        return self.root / "runs" / validate_run_id(run_id)

    @contextlib.contextmanager
    def lock(self, stage: str, key: str, timeout_s: float = -1) -> Iterator[None]:
        """Exclusive per-key lock across processes (released by the OS if the holder dies)."""
        locks = self.root / "locks"
        lock = FileLock(str(locks / f"{validate_stage_name(stage)}-{key}.lock"), timeout=timeout_s)
        try:
            locks.mkdir(parents=True, exist_ok=True)
            lock.acquire()
        except OSError as exc:
            if (err := store_write_error(exc, f"stage {stage}", self.root)) is not None:
                raise err from None
            raise
        try:
            yield
        finally:
            lock.release()

    # -- verification --------------------------------------------------------------------------
    def verify_stage_dir(self, path: Path, key: str | None = None, deep: bool = True) -> list[str]:
        """Problems with a stage directory (empty list = intact). `deep` checks every sha256."""
        return verify_stage_dir(path, key=key, deep=deep)

    def lookup(self, stage: str, key: str, deep: bool = True) -> StageRef | None:
        """Reference to an intact stage directory, or None (missing or damaged = cache miss)."""
        path = self.stage_dir(stage, key)
        if self.verify_stage_dir(path, key=key, deep=deep):
            return None
        return StageRef(stage=stage, key=key, dir=str(path))

    def read_manifest(self, ref: StageRef) -> dict[str, Any]:
        try:
            return json.loads((Path(ref.dir) / MANIFEST).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise StoreError(f"stage {ref.stage} {ref.key}: manifest unreadable ({exc})") from None

    # -- writing -------------------------------------------------------------------------------
    def stale_tmp_dirs(self, stage: str = "*") -> list[Path]:
        """`.tmp-*` stage folders whose writing process is gone (killed mid-stage)."""
        stale = []
        for tmp in sorted((self.root / "stages").glob(f"{stage}/.tmp-*")):
            try:
                pid = int(tmp.name.split("-")[2])
            except (IndexError, ValueError):
                continue
            if not _pid_alive(pid):
                stale.append(tmp)
        return stale

    def _sweep_stale_tmp(self, stage: str = "*") -> None:
        for tmp in self.stale_tmp_dirs(stage):
            shutil.rmtree(tmp, ignore_errors=True)

    def partial_dir(self, stage: str, key: str) -> Path:
        """Stable scratch directory for a resumable stage (survives a killed process)."""
        return self.root / "stages" / validate_stage_name(stage) / f".partial-{key}"

    def discard_partial(self, stage: str, key: str) -> None:
        """Forget a resumable stage's progress (for a forced recomputation)."""
        shutil.rmtree(self.partial_dir(stage, key), ignore_errors=True)

    @contextlib.contextmanager
    def write_stage(
        self,
        stage: str,
        key: str,
        *,
        version: int,
        params: Mapping[str, Any],
        inputs: Mapping[str, str],
        resumable: bool = False,
        extra: Mapping[str, Any] | None = None,
        volatile_files: tuple[str, ...] = (),
    ) -> Iterator[StageWriter]:
        """Write a stage atomically: yield a writer on a private directory, then seal and rename.

        The caller must hold `lock(stage, key)`. If the body raises, nothing is renamed into
        place; a resumable stage keeps its partial directory for the next attempt.
        """
        final = self.stage_dir(stage, key)
        work: Path | None = None
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            if resumable:
                work = self.partial_dir(stage, key)
                work.mkdir(exist_ok=True)
            else:
                self._sweep_stale_tmp(stage)
                work = final.parent / f".tmp-{key}-{os.getpid()}-{secrets.token_hex(4)}"
                work.mkdir()
            writer = StageWriter(work)
            started = time.time()
            yield writer
            files = {}
            for fpath in sorted(p for p in work.rglob("*") if p.is_file()):
                rel = fpath.relative_to(work).as_posix()
                if rel == MANIFEST:
                    continue
                files[rel] = {"sha256": sha256_file(fpath), "bytes": fpath.stat().st_size}
            finished = time.time()
            manifest = {
                "stage": stage,
                "key": key,
                "stage_version": version,
                "parameters": dict(params),
                "inputs": dict(inputs),
                "files": files,
                "schemas": writer.schemas,
                "outside_inputs": dict(sorted(writer.outside.items())),
                "code_version": code_version(),
                "timings": {
                    "started_utc": datetime.fromtimestamp(started, UTC).isoformat(),
                    "finished_utc": datetime.fromtimestamp(finished, UTC).isoformat(),
                    "seconds": round(finished - started, 6),
                },
                **dict(extra or {}),
            }
            # The manifest is written last: a directory without one never looks complete.
            write_json_atomic(work / MANIFEST, manifest)
            _fsync_dir(work)
            if final.exists() and not self._replace_existing(
                stage, key, final, work, volatile_files
            ):
                return  # the stored directory already holds this content: keep it
            os.rename(work, final)
            _fsync_dir(final.parent)
        except BaseException as exc:
            if work is not None and not resumable:
                shutil.rmtree(work, ignore_errors=True)
            if (err := store_write_error(exc, f"stage {stage}", self.root)) is not None:
                raise err from None
            raise

    def _replace_existing(
        self, stage: str, key: str, final: Path, work: Path, volatile_files: tuple[str, ...]
    ) -> bool:
        """A key recomputed over an existing directory: True to put `work` in place.

        Equal content keeps the stored directory (and drops `work`); a damaged directory is moved
        aside; different content is refused, `work` kept as `.rejected-*` for inspection.
        """
        stamp = f"{int(time.time())}-{secrets.token_hex(2)}"
        differences = content_differences(final, work, volatile_files)
        if differences:
            rejected = final.parent / f".rejected-{key}-{stamp}"
            os.rename(work, rejected)
            shown = ", ".join(differences[:3]) + (
                f" (+{len(differences) - 3} more)" if len(differences) > 3 else ""
            )
            raise StoreError(
                f"stage {stage} {key}: recomputed content differs from what the key already names "
                f"({shown}): a non-deterministic stage or a changed input; the stored stage is kept "
                f"and the new result left in {rejected}"
            )
        if not self.verify_stage_dir(final, key=key, deep=True):
            shutil.rmtree(work)
            return False
        # Never delete what was stored: the damaged directory is moved aside.
        os.rename(final, final.parent / f".damaged-{key}-{stamp}")
        return True

    # -- reading -------------------------------------------------------------------------------
    def read_table(
        self, ref: StageRef, schema: TableSchema, name: str | None = None
    ) -> pd.DataFrame:
        path = Path(ref.dir) / f"{name or schema.name}.parquet"
        if not path.is_file():
            raise StoreError(f"stage {ref.stage} {ref.key}: table {path.name} missing")
        table = pq.read_table(path)
        try:
            schema.check(table)
        except SchemaError as exc:
            raise StoreError(f"{path}: {exc}") from None
        # Nullable integer columns (e.g. code_id) stay integers with <NA>, not floats with NaN.
        nullable_ints = {
            c.name for c in schema.columns if c.nullable and pa.types.is_integer(c.type)
        }
        df = table.to_pandas()
        for name in nullable_ints:
            df[name] = table.column(name).to_pandas(types_mapper=pd.ArrowDtype).astype("Int64")
        return df

    # -- runs ----------------------------------------------------------------------------------
    @staticmethod
    def new_run_id() -> str:
        return datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(3)

    def write_run(self, run_id: str, record: Mapping[str, Any]) -> Path:
        rdir = self.run_dir(run_id)
        path = rdir / RUN_FILE
        new = not rdir.exists()
        try:
            rdir.mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, dict(record), sort_keys=False)  # stages stay in pipeline order
        except OSError as exc:
            if new:  # never an empty run folder
                with contextlib.suppress(OSError):
                    rdir.rmdir()
            if (err := store_write_error(exc, f"run {run_id}", self.root)) is not None:
                raise err from None
            raise
        return path

    def read_run(self, run_id: str) -> dict[str, Any]:
        """The run record, checked for shape (a tampered record is a RunRecordError)."""
        path = self.run_dir(run_id) / RUN_FILE
        if not path.is_file():
            raise StoreError(f"run {run_id} not found in store {self.root}")
        try:
            record = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise RunRecordError(f"{path}: run record unreadable (not JSON)") from None
        problems = self.run_record_problems(run_id, record, strict=False)
        if not problems and record.get("run_id") != run_id:
            # A record in another run's folder is never that run (a rerun would mix the two).
            problems = [f"run_id {record.get('run_id')!r} is not the run's own id {run_id!r}"]
        if problems:
            raise RunRecordError(f"{path}: {problems[0]}")
        return dict(record)

    def run_record_problems(self, run_id: str, record: Any, strict: bool = True) -> list[str]:
        """What is malformed in a run record: its shape and stage keys; `strict` (the audit)
        also its run_id and that every stage `dir` is this store's directory for the key."""
        if not isinstance(record, dict):
            return [f"not a run record (a JSON {type(record).__name__}, expected an object)"]
        problems = []
        if strict and record.get("run_id") != run_id:
            problems.append(f"run_id {record.get('run_id')!r} is not the run's own id {run_id!r}")
        for field, kind in (("pipeline", str), ("config", dict), ("stages", dict)):
            if not isinstance(record.get(field), kind):
                got = type(record.get(field)).__name__ if field in record else "missing"
                problems.append(
                    f"{field} is {got}, expected {'text' if kind is str else 'an object'}"
                )
        stages = record.get("stages")
        if not isinstance(stages, dict):
            return problems
        for name, entry in stages.items():
            if not isinstance(entry, dict):
                problems.append(f"stages.{name} is not an object")
                continue
            try:
                validate_stage_name(str(name))
                key = validate_key(entry.get("key"))
            except StoreError as exc:
                problems.append(f"stages.{name}: {exc}")
                continue
            own = self.stage_dir(str(name), key).resolve()
            recorded = entry.get("dir")
            if strict and (not isinstance(recorded, str) or Path(recorded).resolve() != own):
                problems.append(
                    f"stages.{name}.dir {entry.get('dir')!r} is not the store's directory {own}"
                )
        return problems

    def list_runs(self) -> list[str]:
        runs = self.root / "runs"
        return (
            sorted(p.name for p in runs.iterdir() if (p / RUN_FILE).is_file())
            if runs.is_dir()
            else []
        )

    def ref_from_run(self, run: Mapping[str, Any], stage: str) -> StageRef:
        try:
            entry = run["stages"][stage]
        except KeyError:
            raise StoreError(f"run {run.get('run_id')} has no stage {stage!r}") from None
        # Resolve through the store rather than trusting the recorded path; a key that is not
        # hex would otherwise be followed as a path ("../../../tmp").
        key = validate_key(entry.get("key") if isinstance(entry, dict) else None)
        return StageRef(stage=stage, key=key, dir=str(self.stage_dir(stage, key)))


__all__ = [
    "TABLES",
    "OutsideInput",
    "RunRecordError",
    "StageRef",
    "StageWriter",
    "Store",
    "StoreError",
    "content_differences",
    "stage_key",
    "validate_key",
]
