"""Image folders as replays: a duplicated image is refused, naming both places."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ivmp_core.errors import InputError
from tasks.acquire import _refuse_duplicates
from tasks.image_files import replay_source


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
    assert "station 0 main" in msg and "s0_main.png" in msg
    assert "station 2 main" in msg and "s2_main.png" in msg and "\n" not in msg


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
