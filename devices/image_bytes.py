"""Decoding an image file's bytes without a C library writing to the terminal.

libpng reports a truncated PNG by printing `libpng error: PNG input buffer is incomplete` on
stderr before OpenCV returns None, which breaks the CLI's one-line error. A PNG is complete
when its IEND chunk closes it, so a file without one is refused here, before libpng sees it.
"""

from __future__ import annotations

import cv2
import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_IEND = b"IEND\xaeB`\x82"  # the chunk type and its CRC: the last 8 bytes of every PNG


def truncated_png(data: bytes) -> bool:
    """True for bytes that start as a PNG but lack the closing IEND chunk."""
    return data[:8] == PNG_SIGNATURE and _IEND not in data[-1024:]


def decode_image(data: bytes) -> np.ndarray | None:
    """`cv2.imdecode(..., IMREAD_UNCHANGED)` of the bytes; None when they are no complete image."""
    if not data or truncated_png(data):
        return None
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
