"""Stage store: keys, manifests, verification, atomic writes, per-key locking, run ids."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tasks.storage.schemas import POINTS3D, SchemaError
from tasks.storage.store import RunRecordError, Store, StoreError, stage_key, validate_run_id

ROOT = Path(__file__).resolve().parents[3]


def _points(n: int = 5) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(n, 3))
    return pd.DataFrame(
        {
            "target_id": [f"T{i}" for i in range(n)],
            "x_mm": xyz[:, 0],
            "y_mm": xyz[:, 1],
            "z_mm": xyz[:, 2],
            "sx_mm": np.nan,
            "sy_mm": np.nan,
            "sz_mm": np.nan,
            "panel": None,
            "on_surface": True,
        }
    )


def _write(store: Store, key: str = "k1") -> Path:
    with (
        store.lock("flatness", key),
        store.write_stage(
            "flatness", key, version=1, params={"a": 1}, inputs={"points": "p0"}
        ) as w,
    ):
        w.write_table(POINTS3D, _points())
        w.write_json("summary.json", {"x": 1})
    return store.stage_dir("flatness", key)


def test_stage_key_is_deterministic_and_sensitive() -> None:
    k = stage_key("flatness", 1, {"a": 1, "b": [1, 2]}, {"points": "abc"})
    assert k == stage_key("flatness", 1, {"b": [1, 2], "a": 1}, {"points": "abc"})
    assert len(k) == 20
    assert k != stage_key("flatness", 2, {"a": 1, "b": [1, 2]}, {"points": "abc"})
    assert k != stage_key("flatness", 1, {"a": 2, "b": [1, 2]}, {"points": "abc"})
    assert k != stage_key("flatness", 1, {"a": 1, "b": [1, 2]}, {"points": "abd"})
    assert k != stage_key("adjust", 1, {"a": 1, "b": [1, 2]}, {"points": "abc"})


def test_manifest_lists_every_file_and_lookup_hits(tmp_path: Path) -> None:
    store = Store(tmp_path)
    d = _write(store)
    manifest = json.loads((d / "manifest.json").read_text())
    assert set(manifest["files"]) == {"points3d.parquet", "summary.json"}
    assert manifest["key"] == "k1" and manifest["stage"] == "flatness"
    assert manifest["inputs"] == {"points": "p0"} and manifest["parameters"] == {"a": 1}
    assert manifest["schemas"] == {"points3d": POINTS3D.version}
    assert {"package", "git_sha", "dirty"} <= set(manifest["code_version"])
    assert manifest["timings"]["seconds"] >= 0
    ref = store.lookup("flatness", "k1")
    assert ref is not None and Path(ref.dir) == d
    back = store.read_table(ref, POINTS3D)
    pd.testing.assert_frame_equal(
        back[["x_mm", "y_mm", "z_mm"]], _points()[["x_mm", "y_mm", "z_mm"]]
    )


@pytest.mark.parametrize("damage", ["modify", "remove", "add", "manifest"])
def test_damaged_stage_is_a_miss_and_named(tmp_path: Path, damage: str) -> None:
    store = Store(tmp_path)
    d = _write(store)
    if damage == "modify":
        data = bytearray((d / "summary.json").read_bytes())
        data[-2] = ord("2") if data[-2] != ord("2") else ord("3")  # same size, other content
        (d / "summary.json").write_bytes(bytes(data))
    elif damage == "remove":
        (d / "points3d.parquet").unlink()
    elif damage == "add":
        (d / "stray.txt").write_text("x")
    else:
        (d / "manifest.json").unlink()
    assert store.lookup("flatness", "k1") is None
    problems = store.verify_stage_dir(d, key="k1")
    assert problems
    expected = {
        "modify": "summary.json: sha256 mismatch",
        "remove": "points3d.parquet: missing",
        "add": "stray.txt: not in manifest",
        "manifest": "manifest missing",
    }[damage]
    assert any(expected in p for p in problems), problems


def test_recompute_moves_damaged_directory_aside(tmp_path: Path) -> None:
    store = Store(tmp_path)
    d = _write(store)
    (d / "summary.json").write_text("tampered")
    _write(store)
    assert store.lookup("flatness", "k1") is not None
    aside = list((tmp_path / "stages" / "flatness").glob(".damaged-k1-*"))
    assert len(aside) == 1 and (aside[0] / "summary.json").read_text() == "tampered"


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    store = Store(tmp_path)
    with (
        pytest.raises(RuntimeError),
        store.write_stage("flatness", "k2", version=1, params={}, inputs={}) as w,
    ):
        w.write_json("summary.json", {})
        raise RuntimeError("boom")
    assert not store.stage_dir("flatness", "k2").exists()
    assert not list((tmp_path / "stages" / "flatness").glob(".tmp-*"))


_SLOW_WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from tasks.storage.store import Store
    store = Store(sys.argv[1])
    with store.lock("flatness", "kk"), store.write_stage("flatness", "kk", version=1, params={}, inputs={}) as w:
        for i in range(200):
            w.file(f"part{i}.bin").write_bytes(b"x" * 1000)
            if i == 5:
                Path(sys.argv[2]).write_text("started")
            time.sleep(0.05)
""")


def test_kill_during_write_leaves_no_complete_looking_directory(tmp_path: Path) -> None:
    flag = tmp_path / "started"
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITER, str(tmp_path / "store"), str(flag)], cwd=ROOT
    )
    deadline = time.monotonic() + 30
    while not flag.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert flag.exists(), "writer did not start"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    store = Store(tmp_path / "store")
    assert not store.stage_dir("flatness", "kk").exists()
    assert store.lookup("flatness", "kk") is None
    leftovers = list((tmp_path / "store" / "stages" / "flatness").glob(".tmp-kk-*"))
    assert leftovers and not (leftovers[0] / "manifest.json").exists()
    # The next writer sweeps the dead writer's directory and completes (the lock was released).
    with (
        store.lock("flatness", "kk", timeout_s=10),
        store.write_stage("flatness", "kk", version=1, params={}, inputs={}) as w,
    ):
        w.write_json("summary.json", {})
    assert store.lookup("flatness", "kk") is not None
    assert not list((tmp_path / "store" / "stages" / "flatness").glob(".tmp-kk-*"))


_CONCURRENT = textwrap.dedent("""
    import sys, time
    from ivmp_core.params import Params
    from tasks.stage import StageSpec, run_stage
    from tasks.storage.store import Store
    class P(Params):
        n: int = 3
    def compute(writer, params, inputs, store):
        with open(sys.argv[2], "a") as f:
            f.write("computed\\n")
        for i in range(20):
            writer.file(f"f{i}.txt").write_text(str(i))
            time.sleep(0.02)
    r = run_stage(Store(sys.argv[1]), StageSpec("flatness", 1), P(), {}, compute)
    print("cached" if r.cached else "computed")
""")


def test_two_processes_computing_the_same_stage(tmp_path: Path) -> None:
    log = tmp_path / "computations.log"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _CONCURRENT, str(tmp_path / "store"), str(log)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = sorted(p.communicate(timeout=60)[0].strip() for p in procs)
    assert all(p.returncode == 0 for p in procs)
    assert outs == ["cached", "computed"]
    assert log.read_text().count("computed") == 1
    stage_dirs = [p for p in (tmp_path / "store" / "stages" / "flatness").iterdir()]
    assert len(stage_dirs) == 1 and not Store(tmp_path / "store").verify_stage_dir(stage_dirs[0])


@pytest.mark.parametrize("bad", ["../x", "a/b", "", ".hidden", "x" * 101, "a b", "..", "run\n"])
def test_bad_run_ids_are_rejected(bad: str) -> None:
    with pytest.raises(StoreError, match="invalid run id"):
        validate_run_id(bad)


def test_run_records_round_trip_and_missing_run_is_named(tmp_path: Path) -> None:
    store = Store(tmp_path)
    run_id = store.new_run_id()
    store.write_run(run_id, {"run_id": run_id, "pipeline": "points", "config": {}, "stages": {}})
    assert store.read_run(run_id)["run_id"] == run_id
    assert store.list_runs() == [run_id]
    with pytest.raises(StoreError, match="run nope not found"):
        store.read_run("nope")
    # A record that is not a run record is named, never followed.
    for bad, words in (
        ([], "not a run record"),
        ({"run_id": run_id, "pipeline": "points", "config": {}, "stages": []}, "stages is list"),
        (
            {"pipeline": "points", "config": {}, "stages": {"points": {"key": "../../../tmp"}}},
            "invalid stage key",
        ),
    ):
        (store.run_dir(run_id) / "run.json").write_text(json.dumps(bad))
        with pytest.raises(RunRecordError, match=words):
            store.read_run(run_id)
    with pytest.raises(StoreError, match="invalid stage key"):
        store.ref_from_run({"stages": {"points": {"key": "../../../tmp"}}}, "points")


def test_schema_rejects_missing_extra_and_null_columns() -> None:
    df = _points()
    with pytest.raises(SchemaError, match="missing column"):
        POINTS3D.to_arrow(df.drop(columns=["z_mm"]))
    with pytest.raises(SchemaError, match="undeclared column"):
        POINTS3D.to_arrow(df.assign(extra=1))
    with pytest.raises(SchemaError, match="null values"):
        POINTS3D.to_arrow(df.assign(target_id=None))
    table = POINTS3D.to_arrow(df)
    POINTS3D.check(table)
    assert table.schema.metadata[b"ivmp_schema_version"] == str(POINTS3D.version).encode()


def _enospc(path: object) -> OSError:
    import errno

    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def test_a_full_disk_is_one_line_naming_stage_and_path_and_leaves_nothing(tmp_path: Path) -> None:
    store = Store(tmp_path)
    with (
        pytest.raises(StoreError, match=r"^stage flatness: cannot write .*summary\.json: no space"),
        store.write_stage("flatness", "k3", version=1, params={}, inputs={}) as w,
    ):
        raise _enospc(w.file("summary.json"))
    assert not list((tmp_path / "stages" / "flatness").iterdir())
    # pyarrow's writer says the OS message without an errno or a path.
    with (
        pytest.raises(StoreError, match=f"^stage flatness: cannot write {tmp_path}: no space"),
        store.write_stage("flatness", "k3", version=1, params={}, inputs={}),
    ):
        raise OSError("IOError: [Errno 28] No space left on device")
    assert not list((tmp_path / "stages" / "flatness").iterdir())
    # A file outside the store that cannot be read is not the store's problem.
    with (
        pytest.raises(PermissionError),
        store.write_stage("flatness", "k3", version=1, params={}, inputs={}),
    ):
        raise PermissionError(13, "Permission denied", "/etc/shadow")


def test_a_full_disk_at_the_manifest_or_run_record_leaves_no_tmp_and_no_empty_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tasks.storage.store as store_module

    store = Store(tmp_path)

    def full(fd: int) -> None:
        raise _enospc(tmp_path / "x")

    monkeypatch.setattr(store_module.os, "fsync", full)
    with pytest.raises(StoreError, match="^stage flatness: cannot write"):
        _write(store, "k4")
    assert not list((tmp_path / "stages" / "flatness").iterdir())
    with pytest.raises(StoreError, match="^run r1: cannot write .*no space left"):
        store.write_run("r1", {"run_id": "r1"})
    assert not (tmp_path / "runs" / "r1").exists()


def test_a_read_only_store_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    real_mkdir = Path.mkdir

    def read_only(self: Path, *args: object, **kwargs: object) -> None:
        if not self.exists():
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        real_mkdir(self, *args, **kwargs)  # type: ignore[arg-type]

    store = Store(tmp_path)
    monkeypatch.setattr(Path, "mkdir", read_only)
    with pytest.raises(StoreError, match=r"^stage flatness: cannot write .*locks: .*read-only"):
        _write(store, "k5")
    with pytest.raises(
        StoreError, match=r"^run r2: cannot write .*r2: the store is on a read-only"
    ):
        store.write_run("r2", {"run_id": "r2"})


def test_stale_tmp_folders_of_dead_processes_are_listed_and_swept(tmp_path: Path) -> None:
    store = Store(tmp_path)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    stale = tmp_path / "stages" / "extract" / f".tmp-{'a' * 20}-{dead}-beef"
    live = tmp_path / "stages" / "flatness" / f".tmp-{'b' * 20}-{os.getpid()}-cafe"
    for d in (stale, live):
        d.mkdir(parents=True)
    assert store.stale_tmp_dirs() == [stale]
    _write(store, "k6")  # writing any flatness key sweeps only the flatness folder
    assert stale.exists() and live.exists()
    with (
        store.lock("extract", "c" * 20),
        store.write_stage("extract", "c" * 20, version=1, params={}, inputs={}) as w,
    ):
        w.write_json("summary.json", {})
    assert not stale.exists() and store.stale_tmp_dirs() == []
