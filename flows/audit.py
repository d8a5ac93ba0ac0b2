"""The checks of `ivmp audit RUN_ID`: prove that a stored run is intact and its lineage complete.

Checks, for every stage of the run's pipeline: the run record's shape (an object, its own
`run_id`, stage keys of 20 hex digits whose `dir` is this store's directory for the key); the
stage directory exists; every file matches the sha256 and size in its manifest and no file was
added; the manifest's own key recomputes from its stage, version, parameters and inputs; its
inputs are exactly the keys of the run's upstream stages; the parameters follow from the run's
recorded config; every outside input (a point file, replayed images) was read with the sha256
the key records; the recorded schema versions are those of the tables' own metadata and of this
software; the code version is well formed. Any failure is named, one line per file or fact; the
exit code is 3 (a run that is not in the store at all is a usage error, exit 2).

Further checks plug in through `audit_run(..., checks=...)`: each is called as
`check(store, run_record) -> list[str]` on a run whose record is well formed; `--recompute`
(contract 12) adds `flows.audit_recompute.recompute_problems`.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from tasks.storage.schemas import TABLES
from tasks.storage.store import (
    MANIFEST,
    RunRecordError,
    Store,
    StoreError,
    stage_key,
    validate_run_id,
)

AuditCheck = Callable[[Store, dict[str, Any]], list[str]]
_SHA_RE = re.compile(r"^[0-9a-f]{40}$")


def _schema_problems(path: Path, manifest: dict[str, Any]) -> list[str]:
    schemas = manifest.get("schemas")
    if not isinstance(schemas, dict):
        return [f"{path / MANIFEST}: schema versions missing"]
    current = {name: t.version for name, t in TABLES.items()}
    problems = []
    for stem, version in sorted(schemas.items()):
        table = path / f"{stem}.parquet"
        if not isinstance(version, int):
            problems.append(f"{path / MANIFEST}: schema version of {stem} is {version!r}")
            continue
        if table.is_file():
            try:
                meta = pq.read_schema(table).metadata or {}
            except Exception:  # an unreadable table is reported by the file checks
                continue
            stored = meta.get(b"ivmp_schema_version")
            if stored is not None and stored.decode() != str(version):
                problems.append(
                    f"{table}: schema version {stored.decode()} in the file, {version} in the "
                    "manifest"
                )
        if stem in current and current[stem] != version:
            problems.append(
                f"{table}: schema version {version}; this software reads version {current[stem]}"
            )
    return problems


def _code_version_problems(path: Path, manifest: dict[str, Any]) -> list[str]:
    cv = manifest.get("code_version")
    ok = (
        isinstance(cv, dict)
        and isinstance(cv.get("package"), str)
        and bool(cv["package"])
        and (cv.get("git_sha") is None or bool(_SHA_RE.fullmatch(str(cv.get("git_sha")))))
        and cv.get("dirty") in (None, True, False)
    )
    return [] if ok else [f"{path / MANIFEST}: code version malformed ({cv!r})"]


def _outside_problems(
    path: Path, step: Any, params: Any, source: dict[str, Any], manifest: dict[str, Any]
) -> list[str]:
    """Every outside input the key records was read with that very hash (and nothing else)."""
    try:
        declared = step.spec.outside_inputs(params, step.runtime(source))
    except Exception as exc:  # a source that no longer yields the declaration
        return [f"{path / MANIFEST}: outside inputs not derivable from the run's source ({exc})"]
    recorded = manifest.get("outside_inputs")
    if not declared:
        return []
    if not isinstance(recorded, dict):
        return [f"{path / MANIFEST}: no read-hashes recorded for its outside inputs"]
    problems = []
    for o in declared:
        got = recorded.get(o.label)
        got = got if isinstance(got, dict) else {}
        read = got.get("sha256")
        if read is None:
            problems.append(f"{path / MANIFEST}: outside input {o.label}: read-hash missing")
        elif read != o.sha256:
            problems.append(
                f"{path / MANIFEST}: outside input {o.label} ({got.get('path')}) was read with "
                f"sha256 {read}, but the key records {o.sha256}"
            )
    extra = sorted(set(recorded) - {o.label for o in declared})
    problems += [f"{path / MANIFEST}: undeclared outside input {e} was read" for e in extra]
    return problems


def _stage_problems(
    store: Store, run: dict[str, Any], step: Any, config: Any, source: dict[str, Any]
) -> tuple[list[str], int]:
    stages: dict[str, Any] = run["stages"]
    name = step.name
    key = stages[name]["key"]
    path = store.stage_dir(name, key)
    problems = store.verify_stage_dir(path, key=key, deep=True)
    try:
        manifest = store.read_manifest(store.ref_from_run(run, name))
    except StoreError:
        return problems, 0  # already reported by verify_stage_dir
    if not isinstance(manifest, dict):
        return [*problems, f"{path / MANIFEST}: not a JSON object"], 0
    if manifest.get("stage") != name:
        problems.append(f"{path / MANIFEST}: stage {manifest.get('stage')!r}, expected {name}")
    recomputed = stage_key(
        manifest.get("stage", ""),
        manifest.get("stage_version", -1),
        manifest.get("parameters", {}),
        manifest.get("inputs", {}),
    )
    if recomputed != key:
        problems.append(
            f"{path / MANIFEST}: stage, version, parameters or inputs were altered "
            f"(key recomputes to {recomputed})"
        )
    expected_inputs = {i: stages[i]["key"] for i in step.inputs if i in stages}
    if manifest.get("inputs") != expected_inputs:
        problems.append(
            f"{path / MANIFEST}: inputs {manifest.get('inputs')} do not match the run's "
            f"upstream stages {expected_inputs}"
        )
    problems += _schema_problems(path, manifest)
    problems += _code_version_problems(path, manifest)
    try:
        params = step.params(config, {**source, "run_id": run["run_id"]})
    except Exception as exc:
        problems.append(
            f"run {run['run_id']}: stage {name} parameters not derivable from config ({exc})"
        )
        return problems, len(manifest.get("files", {}))
    if params.model_dump(mode="json") != manifest.get("parameters"):
        problems.append(
            f"run {run['run_id']}: stage {name} parameters differ from the run's config"
        )
    problems += _outside_problems(path, step, params, source, manifest)
    return problems, len(manifest.get("files", {}))


def audit_run(
    store: Store, run_id: str, checks: Sequence[AuditCheck] = ()
) -> tuple[list[str], int]:
    """(problems, number of files verified) for run `run_id`.

    Raises StoreError only when the run is not in the store; everything wrong with what is
    there is a problem in the list.
    """
    validate_run_id(run_id)
    try:
        run = store.read_run(run_id)
    except RunRecordError as exc:
        return [str(exc)], 0
    rpath = store.run_dir(run_id) / "run.json"
    problems = [f"{rpath}: {p}" for p in store.run_record_problems(run_id, run, strict=True)]
    if problems:
        return problems, 0
    from flows.run_summary import run_status  # "interrupted" for a run whose process is gone

    if (status := run_status(run)) != "complete":
        stale = len(store.stale_tmp_dirs()) if status == "interrupted" else 0
        problems.append(
            f"run {run_id}: status is {status!r}, not 'complete'"
            + (
                f" ({stale} unfinished stage folder(s) of dead processes in the store, removed"
                " by the next run)"
                if stale
                else ""
            )
        )

    from flows.pipelines import pipeline_steps
    from flows.run_config import config_model

    try:
        steps = pipeline_steps(str(run.get("pipeline", "")))
        config = config_model(str(run.get("pipeline", ""))).model_validate(run["config"])
    except Exception as exc:
        return [*problems, f"run {run_id}: pipeline or recorded config invalid ({exc})"], 0
    source = run.get("source") or {}
    if not isinstance(source, dict):
        return [*problems, f"{rpath}: source is not an object"], 0
    n_files = 0
    stages: dict[str, Any] = run["stages"]
    for step in steps:
        if step.name not in stages:
            problems.append(
                f"run {run_id}: stage {step.name} missing from run.json (lineage incomplete)"
            )
            continue
        found, n = _stage_problems(store, run, step, config, source)
        problems += found
        n_files += n
    extra = sorted(set(stages) - {s.name for s in steps})
    problems += [f"run {run_id}: stage {e} is not part of a {run['pipeline']} run" for e in extra]
    for check in checks:
        problems += check(store, run)
    return problems, n_files


def audit_checks(recompute: bool = False) -> list[AuditCheck]:
    """The optional checks the command line asks for (contract 12: `--recompute`)."""
    if not recompute:
        return []
    try:
        from flows.audit_recompute import recompute_problems
    except ImportError:
        raise StoreError("audit --recompute is not built yet (flows/audit_recompute.py)") from None
    return [recompute_problems]


__all__ = ["AuditCheck", "StoreError", "audit_checks", "audit_run"]
