"""Pairing stored images into rig stations by name or EXIF time (tasks.sources.image_pairing)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ivmp_core.errors import InputError
from tasks.sources.image_pairing import exif_seconds, pair_images
from tests.conftest import shared_data

ROOT = Path(__file__).resolve().parents[3]
PAIR = r"(?P<camera>\d{3})_(?P<frame>\d{4})"


def _png(path: Path, seed: int, size: tuple[int, int] = (16, 12)) -> Path:
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0]), dtype=np.uint8)).save(path)
    return path


def _folder(tmp_path: Path, frames_a: list[int], frames_b: list[int]) -> Path:
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, f in enumerate(frames_a):
        _png(folder / f"043_{f:04d}_Scaled.png", 100 + i)
    for i, f in enumerate(frames_b):
        _png(folder / f"671_{f:04d}_Scaled.png", 200 + i)
    return folder


def test_pairs_by_frame_not_by_sort_order(tmp_path: Path) -> None:
    # 671 misses frame 7: sort order would pair 043_0009 with 671_0011 and so on.
    folder = _folder(tmp_path, [5, 7, 9, 11], [5, 9, 11])
    replay = pair_images(folder, PAIR)
    by_station: dict[int, dict[str, str]] = {}
    for f in replay.files:
        by_station.setdefault(f.station_id, {})[f.camera] = Path(f.path).name
    assert by_station == {
        0: {"main": "043_0005_Scaled.png", "assistant": "671_0005_Scaled.png"},
        1: {"main": "043_0009_Scaled.png", "assistant": "671_0009_Scaled.png"},
        2: {"main": "043_0011_Scaled.png", "assistant": "671_0011_Scaled.png"},
    }
    assert [Path(e.path).name for e in replay.excluded] == ["043_0007_Scaled.png"]
    assert "camera 043 only" in replay.excluded[0].reason
    # The main camera can be the other one.
    swapped = pair_images(folder, PAIR, main_camera="671")
    assert {Path(f.path).name[:3] for f in swapped.files if f.camera == "main"} == {"671"}


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("nomatch", "matches none of its"),
        ("three", "images from 3 cameras"),
        ("duplicate", "given twice"),
        ("same_bytes", "are the same image"),
        ("size", "differ in size"),
        ("groups", "needs the named groups"),
        ("regex", "is not a regular expression"),
        ("one_camera", "one camera only"),
        ("main", "main camera '999'"),
    ],
)
def test_bad_pairing_is_one_line(tmp_path: Path, case: str, message: str) -> None:
    folder = _folder(tmp_path, [5, 7], [5, 7])
    pattern, main = PAIR, None
    if case == "nomatch":
        pattern = r"(?P<camera>cam\d)_(?P<frame>\d+)"
    elif case == "three":
        _png(folder / "999_0005_Scaled.png", 7)
    elif case == "duplicate":
        _png(folder / "043_0005_Scaled.tif", 8)
    elif case == "same_bytes":
        (folder / "671_0009_Scaled.png").write_bytes((folder / "043_0005_Scaled.png").read_bytes())
        _png(folder / "043_0009_Scaled.png", 9)
    elif case == "size":
        _png(folder / "671_0007_Scaled.png", 201, size=(20, 12))
    elif case == "groups":
        pattern = r"(\d{3})_(\d{4})"
    elif case == "regex":
        pattern = r"(?P<camera>\d{3}_(?P<frame>\d{4})"
    elif case == "one_camera":
        for p in folder.glob("671_*"):
            p.unlink()
    elif case == "main":
        main = "999"
    with pytest.raises(InputError, match=message) as err:
        pair_images(folder, pattern, main_camera=main)
    assert "\n" not in str(err.value)


def test_legacy_globs_pair_by_name(tmp_path: Path) -> None:
    folder = tmp_path / "replay"
    folder.mkdir()
    for s in (0, 1, 3):
        _png(folder / f"s{s:03d}_main.png", s)
    for s in (0, 3):
        _png(folder / f"s{s:03d}_assistant.png", 50 + s)
    replay = pair_images(folder)
    pairs = {(Path(f.path).name, f.station_id) for f in replay.files}
    assert pairs == {
        ("s000_main.png", 0),
        ("s000_assistant.png", 0),
        ("s003_main.png", 1),
        ("s003_assistant.png", 1),
    }
    assert [Path(e.path).name for e in replay.excluded] == ["s001_main.png"]


def test_exif_time_formats() -> None:
    a = exif_seconds("2023:10:02 10:31:05")
    assert exif_seconds("10/2/2023 10:31:5.000000") == a
    assert exif_seconds("2023:10:02 10:32:06") - a == 61.0


def test_real_campaign_pairs_by_name_and_by_exif_time(tmp_path: Path) -> None:
    images = shared_data("circ_coded_panel_mmvii", "images")
    by_name = pair_images(images, PAIR)
    assert len(by_name.files) == 38 and len({f.station_id for f in by_name.files}) == 19
    assert [Path(e.path).name for e in by_name.excluded] == ["043_0037_Scaled.tif"]
    # Names hidden: the EXIF times pair the same shots although the clocks differ by ~4 min.
    hidden = tmp_path / "hidden"
    hidden.mkdir()
    for i, p in enumerate(sorted(images.glob("*.tif"))):
        role = "main" if p.name.startswith("043") else "assistant"
        os.symlink(p, hidden / f"{role}_{i:02d}.tif")
    by_time = pair_images(hidden, main_glob="*main*.tif", assistant_glob="*assistant*.tif")

    def stations(replay: object) -> set[tuple[str, str]]:
        out: dict[int, dict[str, str]] = {}
        for f in replay.files:  # type: ignore[attr-defined]
            out.setdefault(f.station_id, {})[f.camera] = Path(f.path).resolve().name
        return {(d["main"], d["assistant"]) for d in out.values()}

    assert stations(by_time) == stations(by_name)
    assert [Path(e.path).resolve().name for e in by_time.excluded] == ["043_0037_Scaled.tif"]


def test_reprocess_cli_refuses_three_cameras_before_storing(tmp_path: Path) -> None:
    folder = _folder(tmp_path, [5], [5])
    _png(folder / "999_0005_Scaled.png", 3)
    store = tmp_path / "store"
    env = {**os.environ, "IVMP_STORE": str(store)}
    out = subprocess.run(
        [sys.executable, "-m", "flows.cli", "reprocess", str(folder), "--pair", PAIR],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "3 cameras" in out.stderr
    assert not store.exists() or not any(store.rglob("run.json"))


def test_reprocess_self_mode_without_a_focal_length_is_one_line(tmp_path: Path) -> None:
    folder = _folder(tmp_path, [5, 7], [5, 7])
    store = tmp_path / "store"
    env = {**os.environ, "IVMP_STORE": str(store)}
    args = ["reprocess", str(folder), "--pair", PAIR, "--set", 'calibrate.mode="self"']
    out = subprocess.run(
        [sys.executable, "-m", "flows.cli", *args, "--set", "calibrate.nominal.sensor_width_mm=23.5"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().count("\n") == 0 and "EXIF has no focal length" in out.stderr
    assert not store.exists() or not any(store.rglob("run.json"))
