"""What a stage directory holds: the writer, outside-input hashing, content comparison.

Part of the store (`tasks.storage.store` re-exports these names); kept apart so that each module stays
one concept: this one knows the files of one stage, the store knows where stages live.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ivmp_core.errors import InputError
from tasks.storage.schemas import TableSchema

MANIFEST = "manifest.json"
# Columns and JSON keys that measure the run (wall-clock time), not the stage's content: they may
# differ between two computations of the same key.
_VOLATILE_NAME_RE = re.compile(r"(^|_)(seconds|t_ns|time_ns|time_us|duration_ns|utc|timings)$")


class StoreError(Exception):
    """A problem with the store or a run in it; the message is one line naming it."""


class RunRecordError(StoreError):
    """A run.json that exists but is not a well-formed run record (tampered or truncated)."""


@dataclass(frozen=True)
class OutsideInput:
    """A file a stage reads from outside the store, and the sha256 its key records for it.

    `label` names the input in the manifest (stable across machines; the path is not identity).
    """

    label: str
    path: str
    sha256: str


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True, default=str)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class StageWriter:
    """Writes one stage into a private directory; `Store.write_stage` renames it into place."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[str, int] = {}
        self.expected_outside: dict[str, OutsideInput] = {}
        self.outside: dict[str, dict[str, Any]] = {}

    def expect_outside(self, inputs: Iterable[OutsideInput]) -> None:
        """Declare the outside inputs the key covers (set by `run_stage` from the stage spec)."""
        self.expected_outside = {o.label: o for o in inputs}

    def read_outside(self, label: str) -> bytes:
        """The bytes of declared outside input `label`, hashed as read and checked against the key.

        Raises InputError (one line: the file and both hashes) when the content is not what the
        key records: the file changed since its hash was taken.
        """
        decl = self.expected_outside.get(label)
        if decl is None:
            raise StoreError(f"{self.path.name}: outside input {label!r} was not declared")
        path = Path(decl.path)
        if path.is_dir():
            raise InputError(f"{path}: is a directory, not a file")
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise InputError(f"{path}: file not found (the stage key records it)") from None
        except OSError as exc:
            raise InputError(f"{path}: cannot read ({exc.strerror})") from None
        got = hashlib.sha256(data).hexdigest()
        if got != decl.sha256:
            raise InputError(
                f"{path}: content changed since it was keyed: the key records sha256 "
                f"{decl.sha256}, the file now has {got}"
            )
        self.outside[label] = {"path": str(path), "sha256": got, "bytes": len(data)}
        return data

    def unread_outside(self) -> list[str]:
        return sorted(set(self.expected_outside) - set(self.outside))

    def write_table(self, schema: TableSchema, df: pd.DataFrame, name: str | None = None) -> Path:
        """Write `df` as `<name or schema.name>.parquet`, cast to the declared schema."""
        table = schema.to_arrow(df)
        out = self.path / f"{name or schema.name}.parquet"
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, out)
        self.schemas[out.stem] = schema.version
        return out

    def write_json(self, name: str, obj: Any) -> Path:
        out = self.path / name
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str))
        return out

    def file(self, relpath: str) -> Path:
        """Path for an arbitrary file (image, HTML, COLMAP model) inside the stage directory."""
        out = self.path / relpath
        out.parent.mkdir(parents=True, exist_ok=True)
        return out


def _is_volatile(name: str) -> bool:
    return bool(_VOLATILE_NAME_RE.search(name))


def _strip_volatile(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip_volatile(v) for k, v in obj.items() if not _is_volatile(str(k))}
    if isinstance(obj, list):
        return [_strip_volatile(v) for v in obj]
    return obj


def _same_content(old: Path, new: Path) -> bool:
    """Whether two files hold the same content, wall-clock measurements aside."""
    try:
        if old.suffix == ".parquet":
            a, b = pq.read_table(old).to_pandas(), pq.read_table(new).to_pandas()
            a = a[[c for c in a.columns if not _is_volatile(str(c))]]
            b = b[[c for c in b.columns if not _is_volatile(str(c))]]
            return bool(a.equals(b))
        if old.suffix == ".json":
            a_obj = _strip_volatile(json.loads(old.read_text()))
            b_obj = _strip_volatile(json.loads(new.read_text()))
            return canonical_json(a_obj) == canonical_json(b_obj)
    except (OSError, ValueError, pa.ArrowException):
        return False
    return False


def content_differences(
    old_dir: Path, new_dir: Path, volatile_files: tuple[str, ...] = ()
) -> list[str]:
    """Files whose content differs between a stored stage and a recomputation of it.

    The stored side is judged by its manifest: a stored file that is damaged counts by the
    sha256 it was recorded with. Without a readable stored manifest nothing can be compared.
    `volatile_files` (names relative to the stage directory) record how the work went (a device
    log), not what it produced, and are not compared.
    """
    try:
        old_files: dict[str, Any] = json.loads((old_dir / MANIFEST).read_text())["files"]
        new_files: dict[str, Any] = json.loads((new_dir / MANIFEST).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    out = []
    for rel in sorted((set(old_files) | set(new_files)) - set(volatile_files)):
        if rel not in new_files:
            out.append(f"{rel} not produced again")
        elif rel not in old_files:
            out.append(f"{rel} new")
        elif old_files[rel].get("sha256") != new_files[rel]["sha256"]:
            old = old_dir / rel
            intact = old.is_file() and sha256_file(old) == old_files[rel].get("sha256")
            if not (intact and _same_content(old, new_dir / rel)):
                out.append(f"{rel} differs")
    return out


def verify_stage_dir(path: Path, key: str | None = None, deep: bool = True) -> list[str]:
    """Problems with a stage directory (empty list = intact). `deep` checks every sha256."""
    if not path.is_dir():
        return [f"{path}: stage directory missing"]
    mpath = path / MANIFEST
    if not mpath.is_file():
        return [f"{mpath}: manifest missing"]
    try:
        manifest = json.loads(mpath.read_text())
        files: dict[str, dict[str, Any]] = manifest["files"]
    except (json.JSONDecodeError, KeyError, TypeError):
        return [f"{mpath}: manifest unreadable"]
    problems: list[str] = []
    if key is not None and manifest.get("key") != key:
        problems.append(f"{mpath}: manifest key {manifest.get('key')} != {key}")
    for rel, meta in sorted(files.items()):
        fpath = path / rel
        if not fpath.is_file():
            problems.append(f"{fpath}: missing")
            continue
        if fpath.stat().st_size != meta.get("bytes"):
            problems.append(
                f"{fpath}: size {fpath.stat().st_size} != {meta.get('bytes')} (modified)"
            )
        elif deep and sha256_file(fpath) != meta.get("sha256"):
            problems.append(f"{fpath}: sha256 mismatch (modified)")
    listed = set(files)
    for fpath in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = fpath.relative_to(path).as_posix()
        if rel != MANIFEST and rel not in listed:
            problems.append(f"{fpath}: not in manifest (added)")
    return problems


__all__ = [
    "MANIFEST",
    "OutsideInput",
    "RunRecordError",
    "StageWriter",
    "StoreError",
    "canonical_json",
    "content_differences",
    "sha256_file",
    "verify_stage_dir",
]
