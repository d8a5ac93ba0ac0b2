"""How a pipeline stage runs: explicit key, store lookup, lock, atomic write (no Prefect here).

Every stage module in `tasks/stages/` declares a `StageSpec` and a compute function
`compute(writer, params, inputs, store, **runtime)`; `run_stage` does the rest. The Prefect cache
policy (`tasks.prefect_tasks.StageCachePolicy`) returns the same stage key, but only while the
stage directory is intact: a missing or damaged directory yields no key, so Prefect runs the task
and the task recomputes the stage.

Outside inputs. A stage that reads a file from outside the store (a point file, a replayed image,
a user's calibration JSON) must let its key cover that file's content. It declares them:

    def _outside(params, runtime) -> list[OutsideInput]:
        return [OutsideInput("rig_json", params.rig_json_path, params.rig_json_sha256)]

    SPEC = StageSpec("calibrate", 1, outside=_outside)

i.e. the sha256 comes from the stage's parameters (so it is in the key), taken when the run is
set up (`sha256_file`), and the path from the parameters or the runtime arguments. `compute` then
reads the file only through `writer.read_outside("rig_json")` (bytes): they are hashed as read,
a mismatch with the key's hash is a one-line `InputError` naming the file and both hashes, and the
read-hash goes into the manifest (`outside_inputs`), where `ivmp audit` checks it against the
key's parameter. A declared input that `compute` did not read is an error too. Callers can check
the files before a run starts with `check_outside_inputs` (a rerun on a changed file then
refuses before anything is recorded).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ivmp_core.errors import InputError
from ivmp_core.params import Params
from tasks.storage.store import (
    OutsideInput,
    StageRef,
    StageWriter,
    Store,
    StoreError,
    sha256_file,
    stage_key,
)

# (params, runtime arguments) -> the outside files the stage reads, with the hashes its key holds.
OutsideDeclaration = Callable[[Any, Mapping[str, Any]], Sequence[OutsideInput]]


@dataclass(frozen=True)
class StageSpec:
    """A pipeline stage: its name and the version that goes into its key (bump on semantic change)."""

    name: str
    version: int
    outside: OutsideDeclaration | None = None
    # Files that record how the work went (a device log), not what it produced: a recomputation
    # under the same key may differ in them (see tasks.storage.store on recomputation).
    volatile_files: tuple[str, ...] = ()

    def outside_inputs(self, params: Params, runtime: Mapping[str, Any]) -> list[OutsideInput]:
        return list(self.outside(params, runtime)) if self.outside is not None else []


@dataclass(frozen=True)
class StageResult:
    """What a stage task returns: a small reference, never the data."""

    ref: StageRef
    cached: bool
    seconds: float


Compute = Callable[..., None]


def key_for(spec: StageSpec, params: Params, inputs: Mapping[str, StageRef]) -> str:
    return stage_key(
        spec.name,
        spec.version,
        params.model_dump(mode="json"),
        {name: ref.key for name, ref in sorted(inputs.items())},
    )


def check_outside_inputs(
    spec: StageSpec, params: Params, runtime: Mapping[str, Any]
) -> list[OutsideInput]:
    """Verify now that every outside input still has the content its key records.

    Raises InputError (the file and both hashes) on the first that does not; returns them.
    """
    declared = spec.outside_inputs(params, runtime)
    for o in declared:
        path = Path(o.path)
        if not path.is_file():
            what = "is a directory, not a file" if path.is_dir() else "file not found"
            raise InputError(f"{path}: {what} (outside input {o.label} of stage {spec.name})")
        got = sha256_file(path)
        if got != o.sha256:
            raise InputError(
                f"{path}: content changed since it was keyed: the key records sha256 "
                f"{o.sha256}, the file now has {got}"
            )
    return declared


def run_stage(
    store: Store,
    spec: StageSpec,
    params: Params,
    inputs: Mapping[str, StageRef],
    compute: Compute,
    *,
    refresh: bool = False,
    resumable: bool = False,
    **runtime: Any,
) -> StageResult:
    """Return the stage from the store, or compute it under the per-key lock and store it.

    `runtime` arguments reach `compute` but not the key (e.g. a source path whose content hash
    is already in `params`, or a progress callback).
    """
    key = key_for(spec, params, inputs)
    t0 = time.perf_counter()
    if not refresh and (ref := store.lookup(spec.name, key)) is not None:
        return StageResult(ref, cached=True, seconds=time.perf_counter() - t0)
    with store.lock(spec.name, key):
        # Another process may have finished it while we waited for the lock.
        if not refresh and (ref := store.lookup(spec.name, key)) is not None:
            return StageResult(ref, cached=True, seconds=time.perf_counter() - t0)
        if refresh and resumable:
            store.discard_partial(spec.name, key)
        with store.write_stage(
            spec.name,
            key,
            version=spec.version,
            params=params.model_dump(mode="json"),
            inputs={name: r.key for name, r in sorted(inputs.items())},
            resumable=resumable,
            volatile_files=spec.volatile_files,
        ) as writer:
            writer.expect_outside(spec.outside_inputs(params, runtime))
            compute(writer, params, dict(inputs), store, **runtime)
            if unread := writer.unread_outside():
                raise StoreError(
                    f"stage {spec.name}: declared outside input(s) {', '.join(unread)} not read "
                    "through writer.read_outside (the key would not cover what was consumed)"
                )
    ref = StageRef(stage=spec.name, key=key, dir=str(store.stage_dir(spec.name, key)))
    return StageResult(ref, cached=False, seconds=time.perf_counter() - t0)


def run_stage_naming_errors(
    store: Store,
    spec: StageSpec,
    params: Params,
    inputs: Mapping[str, StageRef],
    compute: Compute,
    *,
    refresh: bool = False,
) -> StageResult:
    """`run_stage`, with an InputError's one line prefixed by the stage's name, so that the CLI
    says which stage refused its input (the photogrammetry stages, whose errors come from deep in
    the core, use this)."""
    try:
        return run_stage(store, spec, params, inputs, compute, refresh=refresh)
    except InputError as exc:
        raise InputError(f"stage {spec.name}: {exc}") from None


__all__ = [
    "OutsideInput",
    "StageResult",
    "StageSpec",
    "StageWriter",
    "check_outside_inputs",
    "key_for",
    "run_stage",
]
