"""Validation of an already-decoded grey image before target extraction.

Reading files is the caller's job (the extract task and CLI decode PNG/TIFF/JPEG); this module
only checks the array it is given and says in one line what is wrong with it.
"""

from __future__ import annotations

import numpy as np

from ivmp_core.errors import InputError

SUPPORTED_DTYPES = (np.uint8, np.uint16, np.float32, np.float64)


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
        if not (
            np.array_equal(colour[:, :, 0], colour[:, :, 1])
            and np.array_equal(colour[:, :, 0], colour[:, :, 2])
        ):
            raise InputError(
                f"colour image ({image.shape[0]} x {image.shape[1]} x {image.shape[2]}): "
                "target extraction needs a grey image; convert it (e.g. read it as greyscale)"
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
