"""Issue 11: a stage key always names the same content; audit sees what was consumed.

The reproduction of the cache poisoning (a changed point file rerun under the old key), the
replay equivalent, recomputation under an existing key, damaged stages met by a rerun, and
tampered run records. Store-level tests need no Prefect server; CLI tests use the session's.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ivmp_core.errors import InputError
from ivmp_core.params import Params
from tasks.stage import StageSpec, check_outside_inputs, run_stage
from tasks.storage.store import OutsideInput, Store, StoreError
from tests.flows.ivmp_process import ivmp


def _points_csv(path: Path, scale: float = 1.0, seed: int = 1) -> Path:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 1000, size=(60, 2))
    z = rng.uniform(0, 1, size=60) * scale
    pd.DataFrame({"x": xy[:, 0], "y": xy[:, 1], "z": z}).to_csv(path, index=False)
    return path


# -- store level: outside inputs, recomputation under an existing key ---------------------------
class _P(Params):
    sha256: str
    salt: int = 0


def _outside(params: _P, runtime: dict) -> list[OutsideInput]:
    return [OutsideInput("src", runtime["path"], params.sha256)]


SPEC = StageSpec("points", 1, outside=_outside)


def _copy_compute(writer, params, inputs, store, *, path: str) -> None:
    writer.file("copy.bin").write_bytes(writer.read_outside("src"))


def test_outside_input_is_hashed_as_read_and_refused_when_changed(tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    src = tmp_path / "src.bin"
    src.write_bytes(b"original")
    params = _P(sha256=hashlib.sha256(b"original").hexdigest())
    ref = run_stage(store, SPEC, params, {}, _copy_compute, path=str(src)).ref
    manifest = json.loads((Path(ref.dir) / "manifest.json").read_text())
    assert manifest["outside_inputs"]["src"]["sha256"] == params.sha256

    src.write_bytes(b"changed!")
    new_sha = hashlib.sha256(b"changed!").hexdigest()
    with pytest.raises(InputError) as exc:
        check_outside_inputs(SPEC, params, {"path": str(src)})
    assert (
        str(src) in str(exc.value) and params.sha256 in str(exc.value) and new_sha in str(exc.value)
    )
    # The stage itself refuses too (the check is at read time, not only before the run).
    with pytest.raises(InputError, match=new_sha):
        run_stage(store, SPEC, params, {}, _copy_compute, refresh=True, path=str(src))
    assert (Path(ref.dir) / "copy.bin").read_bytes() == b"original"
    assert store.lookup("points", ref.key) is not None


def test_declared_outside_input_must_be_read(tmp_path: Path) -> None:
    src = tmp_path / "src.bin"
    src.write_bytes(b"x")
    params = _P(sha256=hashlib.sha256(b"x").hexdigest())

    def lazy(writer, params, inputs, store, *, path: str) -> None:
        writer.file("copy.bin").write_bytes(Path(path).read_bytes())  # bypasses the check

    with pytest.raises(StoreError, match="not read"):
        run_stage(Store(tmp_path / "s"), SPEC, params, {}, lazy, path=str(src))


def _counter_compute(writer, params, inputs, store) -> None:
    n = int(Path(store.root, "n.txt").read_text()) if Path(store.root, "n.txt").exists() else 0
    Path(store.root, "n.txt").write_text(str(n + 1))
    writer.write_json("summary.json", {"value": n, "seconds": 0.1 * n})


class _Q(Params):
    a: int = 1


def test_recompute_never_puts_other_content_under_a_key(tmp_path: Path) -> None:
    store = Store(tmp_path)
    spec = StageSpec("flatness", 1)
    (tmp_path / "n.txt").write_text("0")
    ref = run_stage(store, spec, _Q(), {}, _counter_compute).ref
    stage_dir = Path(ref.dir)
    # A non-deterministic stage: the refresh computes value 1 under the key of value 0.
    with pytest.raises(StoreError, match="differs from what the key already names"):
        run_stage(store, spec, _Q(), {}, _counter_compute, refresh=True)
    assert json.loads((stage_dir / "summary.json").read_text())["value"] == 0
    assert store.lookup("flatness", ref.key) is not None
    assert len(list(stage_dir.parent.glob(f".rejected-{ref.key}-*"))) == 1

    # Equal content (wall-clock keys aside): the stored directory is kept, nothing piles up.
    def same(writer, params, inputs, store) -> None:
        writer.write_json("summary.json", {"value": 0, "seconds": 123.0})

    before = (stage_dir / "manifest.json").read_bytes()
    run_stage(store, spec, _Q(), {}, same, refresh=True)
    assert (stage_dir / "manifest.json").read_bytes() == before
    assert sorted(p.name for p in stage_dir.parent.iterdir() if p.name.startswith(".")) == [
        p.name for p in stage_dir.parent.glob(f".rejected-{ref.key}-*")
    ]


def test_same_size_damage_is_named_damaged_when_moved_aside(tmp_path: Path) -> None:
    store = Store(tmp_path)
    spec = StageSpec("flatness", 1)

    def compute(writer, params, inputs, store) -> None:
        writer.write_json("summary.json", {"value": 7})

    ref = run_stage(store, spec, _Q(), {}, compute).ref
    path = Path(ref.dir) / "summary.json"
    path.write_text(path.read_text().replace("7", "8"))  # same size, other content
    assert store.lookup("flatness", ref.key) is None
    run_stage(store, spec, _Q(), {}, compute)
    parent = Path(ref.dir).parent
    assert len(list(parent.glob(f".damaged-{ref.key}-*"))) == 1
    assert not list(parent.glob(".superseded-*"))
    assert json.loads(path.read_text())["value"] == 7


# -- replayed image folders (what `ivmp reprocess FOLDER` acquires) ----------------------------
def _images(folder: Path, n: int = 2) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        for cam in ("main", "assistant"):
            cv2.imwrite(str(folder / f"s{k}_{cam}.png"), rng.integers(0, 255, (48, 64), np.uint8))
    return folder


def test_replay_of_a_changed_image_is_refused_and_a_new_replay_is_a_new_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tasks.sources.image_files import replay_source
    from tasks.stages import acquire, extract
    from tasks.stages.acquire import AcquireParams

    folder = _images(tmp_path / "imgs")
    store = Store(tmp_path / "store")
    params = AcquireParams(replay=replay_source(folder, "*main*.png", "*assistant*.png"))
    first = run_stage(store, acquire.SPEC, params, {}, acquire._compute, resumable=True).ref
    manifest = json.loads((Path(first.dir) / "manifest.json").read_text())
    assert set(manifest["outside_inputs"]) == {"main/0", "main/1", "assistant/0", "assistant/1"}

    # The extract stage on it shows its progress as plain lines (stderr is not a terminal).
    run_stage(store, extract.SPEC, extract.ExtractionParams(), {"acquire": first}, extract._compute)
    err = capsys.readouterr().err
    assert "extract: image 4/4" in err and "\r" not in err

    changed = folder / "s1_main.png"
    cv2.imwrite(str(changed), np.full((48, 64), 7, np.uint8))
    with pytest.raises(InputError, match="content changed since it was keyed") as exc:
        check_outside_inputs(acquire.SPEC, params, {})
    assert str(changed) in str(exc.value)
    with pytest.raises(InputError, match=str(changed)):
        run_stage(store, acquire.SPEC, params, {}, acquire._compute, refresh=True, resumable=True)

    again = AcquireParams(replay=replay_source(folder, "*main*.png", "*assistant*.png"))
    second = run_stage(store, acquire.SPEC, again, {}, acquire._compute, resumable=True)
    assert second.ref.key != first.key and not second.cached
    # The first key still names the original images.
    assert store.lookup("acquire", first.key) is not None
    stored = cv2.imread(str(Path(first.dir) / "images" / "s001_main.png"), cv2.IMREAD_UNCHANGED)
    assert int(stored.std()) > 10  # the noise image, not the flat replacement


# -- run records: tampered run.json, audit exit 3, rerun one line ------------------------------
def _fake_run(store_root: Path, run_id: str, record: object) -> None:
    d = store_root / "runs" / run_id
    d.mkdir(parents=True, exist_ok=True)
    (d / "run.json").write_text(json.dumps(record))


@pytest.mark.parametrize(
    ("record", "words"),
    [
        ([], "not a run record"),
        ({"run_id": "r1", "pipeline": "points", "config": {}, "stages": []}, "stages is list"),
        ({"run_id": "r1", "pipeline": "points", "stages": {}}, "config is missing"),
        (
            {
                "run_id": "r1",
                "pipeline": "points",
                "config": {},
                "stages": {"points": {"key": "../../../tmp"}},
            },
            "invalid stage key",
        ),
        (
            {
                "run_id": "r1",
                "pipeline": "points",
                "config": {},
                "stages": {"points": {"key": "0" * 20, "dir": "/tmp"}},
            },
            "is not the store's directory",
        ),
        (
            {"run_id": "other", "pipeline": "points", "config": {}, "stages": {}},
            "not the run's own",
        ),
    ],
)
def test_audit_of_a_tampered_run_record_exits_3_naming_it(
    tmp_path: Path, record: object, words: str
) -> None:
    store = tmp_path / "store"
    _fake_run(store, "r1", record)
    out = ivmp("audit", "r1", "--store", str(store))
    assert out.returncode == 3, (out.stdout, out.stderr)
    assert words in out.stdout and "Traceback" not in out.stdout + out.stderr, out.stdout
    if words in ("not a run record", "invalid stage key", "not the run's own"):
        rerun = ivmp("rerun", "r1", "--from", "flatness", "--store", str(store))
        assert rerun.returncode == 2 and len(rerun.stderr.strip().splitlines()) == 1, rerun.stderr


def test_runs_shows_a_killed_run_as_interrupted(tmp_path: Path) -> None:
    store = tmp_path / "store"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    base = {"pipeline": "points", "config": {}, "stages": {}, "host": None}
    _fake_run(store, "r-dead", {**base, "run_id": "r-dead", "status": "running", "pid": dead.pid})
    _fake_run(store, "r-live", {**base, "run_id": "r-live", "status": "running", "pid": 1})
    _fake_run(store, "r-done", {**base, "run_id": "r-done", "status": "complete", "pid": dead.pid})
    out = ivmp("runs", "--json", "--store", str(store))
    assert out.returncode == 0, out.stderr
    status = {r["run_id"]: r["status"] for r in json.loads(out.stdout)}
    assert status == {"r-dead": "interrupted", "r-live": "running", "r-done": "complete"}


# -- the reproduction of the issue, end to end ---------------------------------------------------
@pytest.fixture
def store_env(prefect_server: dict[str, str], tmp_path: Path) -> dict[str, str]:
    return {**prefect_server, "IVMP_STORE": str(tmp_path / "store")}


def _json(out: subprocess.CompletedProcess[str]) -> dict:
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.server
def test_changed_point_file_cannot_poison_the_cache(
    store_env: dict[str, str], tmp_path: Path
) -> None:
    store = Path(store_env["IVMP_STORE"])
    src = _points_csv(tmp_path / "src.csv")
    original = tmp_path / "original.csv"
    shutil.copy(src, original)
    first = _json(ivmp("flatness", str(src), "--store", "--json", env=store_env))
    _points_csv(src, scale=2.0)  # the user edits the z values in place

    refused = ivmp("rerun", first["run_id"], "--from", "points", env=store_env)
    assert refused.returncode == 2, refused.stderr
    line = refused.stderr.strip().splitlines()
    assert len(line) == 1 and str(src) in line[0] and "sha256" in line[0], refused.stderr
    assert len(list((store / "runs").iterdir())) == 1  # nothing recorded

    # Asked for explicitly, the changed file is a new points key (and the new figure).
    rekeyed = _json(
        ivmp(
            "rerun",
            first["run_id"],
            "--from",
            "points",
            "--set",
            f"points.path={src}",
            "--json",
            env=store_env,
        )
    )
    assert rekeyed["stages"]["points"]["key"] != first_points_key(store, first["run_id"])
    assert rekeyed["flatness_mm"] == pytest.approx(_flatness(src), abs=1e-12)
    assert abs(rekeyed["flatness_mm"] - first["flatness_mm"]) > 0.1

    fresh = _json(ivmp("flatness", str(original), "--store", "--json", env=store_env))
    assert fresh["flatness_mm"] == pytest.approx(first["flatness_mm"], abs=1e-12)

    # A rerun with unchanged parameters reuses the intact stages: the store does not grow.
    n_dirs = len(list((store / "stages" / "flatness").iterdir()))
    same = _json(ivmp("rerun", first["run_id"], "--from", "flatness", "--json", env=store_env))
    assert same["stages"]["flatness"]["cached"] is True
    assert len(list((store / "stages" / "flatness").iterdir())) == n_dirs

    for run in (first, rekeyed, fresh, same):
        audit = ivmp("audit", run["run_id"], env=store_env)
        assert audit.returncode == 0, audit.stdout

    # Audit compares the recorded read-hash with the key's parameter.
    rec = json.loads((store / "runs" / first["run_id"] / "run.json").read_text())
    mpath = Path(rec["stages"]["points"]["dir"]) / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["outside_inputs"]["points_file"]["sha256"] = "f" * 64
    mpath.write_text(json.dumps(manifest))
    audit = ivmp("audit", first["run_id"], env=store_env)
    assert audit.returncode == 3 and "outside input points_file" in audit.stdout, audit.stdout


def _flatness(path: Path) -> float:
    from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
    from tasks.sources.point_files import read_points_file

    xyz = read_points_file(path)[["x_mm", "y_mm", "z_mm"]].to_numpy()
    return evaluate_flatness(xyz, FlatnessParams(method="exact")).flatness_mm


def first_points_key(store: Path, run_id: str) -> str:
    return json.loads((store / "runs" / run_id / "run.json").read_text())["stages"]["points"]["key"]


@pytest.mark.server
def test_damaged_reused_stage_met_by_rerun_is_one_line_and_records_nothing(
    store_env: dict[str, str], tmp_path: Path
) -> None:
    store = Path(store_env["IVMP_STORE"])
    run = _json(
        ivmp(
            "flatness",
            str(_points_csv(tmp_path / "p.csv", seed=4)),
            "--store",
            "--json",
            env=store_env,
        )
    )
    rec = json.loads((store / "runs" / run["run_id"] / "run.json").read_text())
    table = Path(rec["stages"]["points"]["dir"]) / "points3d.parquet"
    data = bytearray(table.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other content
    table.write_bytes(bytes(data))
    out = ivmp("rerun", run["run_id"], "--from", "flatness", env=store_env)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "damaged" in lines[0] and "points" in lines[0], out.stderr
    assert [p.name for p in (store / "runs").iterdir()] == [run["run_id"]]


def test_audit_of_a_killed_run_says_interrupted_and_counts_its_leftovers(tmp_path: Path) -> None:
    from flows.audit import audit_run
    from tasks.storage.store import Store

    store = tmp_path / "store"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    record = {"pipeline": "points", "config": {}, "stages": {}, "host": None}
    _fake_run(store, "r-dead", {**record, "run_id": "r-dead", "status": "running", "pid": dead.pid})
    (store / "stages" / "flatness" / f".tmp-{'a' * 20}-{dead.pid}-beef").mkdir(parents=True)
    problems, _ = audit_run(Store(store), "r-dead")
    assert problems[0].startswith("run r-dead: status is 'interrupted', not 'complete' (1 unfin")


def test_reprocess_json_carries_flatness_verdict_and_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from flows.run_summary import reprocess_output

    store = tmp_path / "store"
    monkeypatch.setenv("IVMP_STORE", str(store))
    keys = {"flatness": "a" * 20, "report": "b" * 20}
    flat = store / "stages" / "flatness" / keys["flatness"]
    report = store / "stages" / "report" / keys["report"]
    for d in (flat, report):
        d.mkdir(parents=True)
    (flat / "summary.json").write_text(json.dumps({"flatness_mm": 1.04, "flatness_u_mm": 0.02}))
    verdict = {"verdict": "PASS", "status": "pass", "reason": "inside the acceptance zone"}
    (report / "report.json").write_text(json.dumps({"verdict": verdict}))
    record = {"run_id": "r1", "stages": {s: {"key": k} for s, k in keys.items()}}
    out = reprocess_output(record, 48)
    assert out["flatness_mm"] == 1.04 and out["flatness_u_mm"] == 0.02
    assert out["verdict"] == "PASS" and out["report"] == str(report / "report.html")
    assert out["excluded_target_ids"] == [] and out["scale"] is None
    assert out["n_images"] == 48 and out["run_id"] == "r1"
    assert "flatness_mm" not in reprocess_output({"run_id": "r2", "stages": {}}, 2)
