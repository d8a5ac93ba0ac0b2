"""The grey image target extraction works on: colour conversion and validation.

Reading files is the caller's job (the extract task and CLI decode PNG/TIFF/JPEG); this module
converts a colour array (channel order RGB(A), as `tasks.sources.image_files.read_image` returns it) to
grey, checks the array it is given and says in one line what is wrong with it.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from ivmp_core.errors import InputError

SUPPORTED_DTYPES = (np.uint8, np.uint16, np.float32, np.float64)

Channel = Literal["luma", "green", "red", "blue"]
"""How a colour image becomes grey: luma = ITU-R BT.601 weights 0.299 R + 0.587 G + 0.114 B
(OpenCV's ``cvtColor`` RGB2GRAY, rounded to the input dtype), or one colour channel as it is
(retro-reflective targets under a ring flash are often sharpest in one channel)."""

LUMA_WEIGHTS = (0.299, 0.587, 0.114)
_CHANNEL_INDEX = {"red": 0, "green": 1, "blue": 2}


def grey_for_extraction(image: object, channel: Channel = "luma") -> tuple[np.ndarray, str]:
    """(2-D grey array, conversion applied) of a decoded image, validated as in
    `validate_grey_image`.

    The conversion is ``"none"`` for a grey image, ``"none (identical colour channels)"`` for
    grey stored as RGB, ``"luma BT.601 (0.299 R + 0.587 G + 0.114 B)"`` or ``"<name> channel"``
    for a colour image (RGB or RGBA; alpha is ignored).
    """
    if isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] in (3, 4):
        if image.dtype.type not in SUPPORTED_DTYPES:
            raise InputError(
                f"unsupported image dtype {image.dtype}: expected uint8, uint16, float32 or float64"
            )
        colour = image[:, :, :3]
        if image.size and not _identical_channels(colour):
            if channel == "luma":
                work = colour.astype(np.float32) if colour.dtype == np.float64 else colour
                grey = cv2.cvtColor(np.ascontiguousarray(work), cv2.COLOR_RGB2GRAY)
                r, g, b = LUMA_WEIGHTS
                return validate_grey_image(grey), f"luma BT.601 ({r} R + {g} G + {b} B)"
            plane = np.ascontiguousarray(colour[:, :, _CHANNEL_INDEX[channel]])
            return validate_grey_image(plane), f"{channel} channel"
        return validate_grey_image(image), "none (identical colour channels)"
    return validate_grey_image(image), "none"


def _identical_channels(colour: np.ndarray) -> bool:
    return bool(
        np.array_equal(colour[:, :, 0], colour[:, :, 1])
        and np.array_equal(colour[:, :, 0], colour[:, :, 2])
    )


def validate_grey_image(image: object) -> np.ndarray:
    """Check a decoded image and return it as a 2-D grey array (no copy when already valid).

    Accepted: shape (H, W) or (H, W, 1); also (H, W, 3) or (H, W, 4) whose colour channels are
    identical (grey stored as RGB, as many JPEG writers do), reduced to its first channel.
    dtypes uint8, uint16 (any bit depth up to 16) or float32/float64 (finite values).

    Raises:
        InputError: not an array, empty, smaller than 8 x 8 px, a real colour image, an
            unsupported dtype, or non-finite float values.
    """
    if image is None:
        raise InputError("no image: the file could not be decoded")
    if not isinstance(image, np.ndarray):
        raise InputError(f"image must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise InputError(f"empty image (shape {image.shape})")
    if image.dtype.type not in SUPPORTED_DTYPES:
        raise InputError(
            f"unsupported image dtype {image.dtype}: expected uint8, uint16, float32 or float64"
        )
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        colour = image[:, :, :3]
        if not _identical_channels(colour):
            raise InputError(
                f"colour image ({image.shape[1]} x {image.shape[0]} px, {image.shape[2]} "
                "channels): "
                "expected grey here; use grey_for_extraction to convert it"
            )
        image = colour[:, :, 0]
    if image.ndim != 2:
        raise InputError(f"image must be 2-D grey (H, W), got shape {image.shape}")
    if min(image.shape) < 8:
        raise InputError(
            f"image too small for target extraction: {image.shape[1]} x {image.shape[0]} px"
        )
    if image.dtype.kind == "f" and not np.all(np.isfinite(image)):
        raise InputError("image contains NaN or infinite values")
    return image
