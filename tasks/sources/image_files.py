"""Reading and writing image files (PNG, TIFF, JPEG) for the acquire and extract stages and the CLI.

Decoding is I/O, so it lives here; the core receives arrays. 8- and 16-bit grey are kept as they
are (`cv2.IMREAD_UNCHANGED`); the core decides whether a colour array is acceptable.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from devices.image_bytes import decode_image, truncated_png
from ivmp_core.errors import InputError

if TYPE_CHECKING:
    import pandas as pd

    from tasks.sources.replay import ReplaySource

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm")


def read_image(path: Path | str) -> np.ndarray:
    """Decode an image file as stored (8/16-bit, grey or colour), or raise InputError naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image file not found")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: image file is empty")
    data = path.read_bytes()
    if truncated_png(data):
        raise InputError(f"{path}: truncated PNG (the file ends before its IEND chunk)")
    # libtiff warns on stderr about every vendor tag it does not know (a camera TIFF has
    # several); an unreadable file is still reported below, in one line.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        image = decode_image(data)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if image is None:
        raise InputError(f"{path}: not a readable image (truncated or unsupported format)")
    if image.ndim == 3:
        # OpenCV decodes colour as BGR(A); keep channel order RGB(A) for anyone inspecting it.
        image = cv2.cvtColor(
            image, cv2.COLOR_BGRA2RGBA if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
        )
    return image


def write_image(path: Path | str, image: np.ndarray) -> None:
    """Encode `image` losslessly (PNG or TIFF by suffix); raise OSError if encoding fails."""
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise OSError(f"{path}: could not encode image")
    path.write_bytes(buf.tobytes())


def to_grey(image: np.ndarray) -> np.ndarray:
    """Luma (ITU-R BT.601, OpenCV's weights) of an RGB(A) image, same dtype."""
    code = cv2.COLOR_RGBA2GRAY if image.shape[2] == 4 else cv2.COLOR_RGB2GRAY
    return cv2.cvtColor(image, code)


def replay_source(folder: Path | str, main_glob: str, assistant_glob: str) -> ReplaySource:
    """The stored images of a folder as a replay, paired by name (`tasks.sources.image_pairing`)."""
    from tasks.sources.image_pairing import pair_images

    return pair_images(folder, main_glob=main_glob, assistant_glob=assistant_glob)


def refuse_duplicate_images(images: Iterable[tuple[str, str]]) -> None:
    """Raise InputError when two (sha256, description) entries have the same content: one image
    at two stations (or both cameras) would be counted as two independent views."""
    seen: dict[str, str] = {}
    for sha, what in images:
        if sha in seen:
            raise InputError(
                f"the same image (sha256 {sha[:12]}) is {seen[sha]} and {what}: a duplicated "
                "image would count as an independent view; replace or remove one"
            )
        seen[sha] = what


def refuse_duplicate_rows(images: pd.DataFrame, column: str) -> None:
    """`refuse_duplicate_images` over the rows of an images table, by its content-hash `column`
    (``sha256`` or ``source_sha256``), each described by station, camera and source path."""
    where = images.get("source_path", images["path"])
    refuse_duplicate_images(
        (str(sha), f"station {st} {cam} ({p})")
        for sha, st, cam, p in zip(
            images[column], images["station_id"], images["camera"], where, strict=True
        )
    )
