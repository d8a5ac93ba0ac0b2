"""Image folders as replays: a duplicated image is refused, naming both places."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ivmp_core.errors import InputError
from tasks.sources.image_files import refuse_duplicate_rows as _refuse_duplicates
from tasks.sources.image_files import replay_source


def _folder(tmp_path: Path, n: int = 3) -> Path:
    rng = np.random.default_rng(4)
    for k in range(n):
        for cam in ("main", "assistant"):
            cv2.imwrite(str(tmp_path / f"s{k}_{cam}.png"), rng.integers(0, 255, (24, 32), np.uint8))
    return tmp_path


def test_an_image_copied_to_a_second_station_is_refused_naming_both(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    assert len(replay_source(folder, "*main*.png", "*assistant*.png").files) == 6
    (folder / "s2_main.png").write_bytes((folder / "s0_main.png").read_bytes())
    with pytest.raises(InputError, match="same image") as err:
        replay_source(folder, "*main*.png", "*assistant*.png")
    msg = str(err.value)
    # Pairing names each copy by its camera and frame (stations are not numbered yet).
    assert "s0_main.png (camera main frame s0_.png)" in msg
    assert "s2_main.png (camera main frame s2_.png)" in msg and "\n" not in msg


def test_acquired_images_with_one_content_are_refused() -> None:
    table = pd.DataFrame(
        {
            "station_id": [0, 0, 1, 1],
            "camera": ["main", "assistant"] * 2,
            "path": [f"images/s{s:03d}_{c}.png" for s in (0, 1) for c in ("main", "assistant")],
            "sha256": ["a" * 64, "b" * 64, "c" * 64, "b" * 64],
        }
    )
    with pytest.raises(InputError, match=r"station 0 assistant .* and station 1 assistant"):
        _refuse_duplicates(table, "sha256")
    _refuse_duplicates(table.iloc[:3], "sha256")


def test_a_colour_replay_says_it_was_made_grey_on_acquisition(tmp_path: Path) -> None:
    from tasks.stage import run_stage
    from tasks.stages import acquire, extract
    from tasks.stages.acquire import AcquireParams
    from tasks.storage.schemas import EXTRACTION_STATUS, IMAGES
    from tasks.storage.store import Store

    (tmp_path / "imgs").mkdir()
    folder = _folder(tmp_path / "imgs")
    colour = np.random.default_rng(5).integers(0, 255, (24, 32, 3), np.uint8)
    cv2.imwrite(str(folder / "s1_main.png"), colour)
    store = Store(tmp_path / "store")
    params = AcquireParams(replay=replay_source(folder, "*main*.png", "*assistant*.png"))
    acq = run_stage(store, acquire.SPEC, params, {}, acquire._compute, resumable=True).ref
    images = store.read_table(acq, IMAGES).set_index("image_id")
    assert images.loc["s001_main", "grey_conversion"].startswith("luma")
    assert images.loc["s000_main", "grey_conversion"] == "none"
    ext = run_stage(
        store, extract.SPEC, extract.ExtractionParams(), {"acquire": acq}, extract._compute
    ).ref
    status = store.read_table(ext, EXTRACTION_STATUS).set_index("image_id")["grey_conversion"]
    assert status["s001_main"].startswith("luma") and status["s001_main"].endswith("acquisition")
    assert status["s000_main"] == "none"


def test_a_truncated_png_is_one_line_and_libpng_stays_silent(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    from devices.camera import CameraError
    from devices.camera_replay import ReplayCamera
    from tasks.sources.image_files import read_image

    img = np.random.default_rng(0).integers(0, 255, (300, 400), np.uint8)
    data = cv2.imencode(".png", img)[1].tobytes()
    path = tmp_path / "cut.png"
    path.write_bytes(data[: len(data) - 12])  # what libpng calls "input buffer is incomplete"
    with pytest.raises(InputError, match=r"cut\.png: truncated PNG"):
        read_image(path)
    with ReplayCamera([path], "main") as cam, pytest.raises(CameraError, match="cannot decode"):
        cam.trigger()
        cam.grab()
    assert capfd.readouterr().err == ""
    path.write_bytes(data)
    assert (read_image(path) == img).all()
