"""Replay camera: serves a stored folder of images, one per trigger, in order.

Lets a past acquisition be reprocessed through the same acquisition code path. Files are
read unchanged (8- or 16-bit grey PNG/TIFF; colour files are converted to grey).
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from devices.camera import Camera, CameraError, Frame
from devices.image_bytes import decode_image

# How a colour file becomes the grey frame a metrology camera would deliver.
GREY_CONVERSION = "luma (ITU-R BT.601 weights, OpenCV) of a colour replay file, on acquisition"


class ReplayCamera(Camera):
    """Serves ``paths`` in the given order; the n-th trigger yields ``paths[n]``."""

    def __init__(
        self, paths: Sequence[Path | str], name: str, data: Sequence[bytes] | None = None
    ) -> None:
        super().__init__(name)
        self._paths = [Path(p) for p in paths]
        # Encoded file contents already read (and hashed) by the caller: served instead of
        # reading the files again, so what is decoded is exactly what was hashed.
        self._data = list(data) if data is not None else None
        if self._data is not None and len(self._data) != len(self._paths):
            raise ValueError("one data item per path")
        self._pending: collections.deque[tuple[int, int]] = collections.deque()

    @classmethod
    def from_bytes(
        cls, data: Sequence[bytes], paths: Sequence[Path | str], name: str
    ) -> ReplayCamera:
        """Serves the encoded images `data` (their files' names in `paths`, for messages)."""
        return cls(paths, name, data=data)

    @classmethod
    def from_folder(cls, folder: Path | str, pattern: str, name: str) -> ReplayCamera:
        """All files of ``folder`` matching ``pattern``, in sorted name order."""
        return cls(sorted(Path(folder).glob(pattern)), name)

    @property
    def remaining(self) -> int:
        """Images not yet triggered."""
        return len(self._paths) - self._triggers if self.is_open else len(self._paths)

    def _open_backend(self) -> None:
        if not self._paths:
            raise CameraError(self.name, "replay folder has no matching images")
        missing = [p for p in self._paths if not p.is_file()] if self._data is None else []
        if missing:
            raise CameraError(self.name, f"replay image missing: {missing[0]}")
        self._pending.clear()

    def _trigger_backend(self, frame_id: int, timestamp_ns: int) -> None:
        if frame_id >= len(self._paths):
            raise CameraError(self.name, f"replay exhausted after {len(self._paths)} images")
        self._pending.append((frame_id, timestamp_ns))

    def _grab_backend(self, timeout_s: float) -> Frame:
        if not self._pending:
            raise CameraError(self.name, "grab() without a pending trigger")
        frame_id, timestamp_ns = self._pending.popleft()
        path = self._paths[frame_id]
        data = self._data[frame_id] if self._data is not None else Path(path).read_bytes()
        image = decode_image(data)
        if image is None:
            raise CameraError(self.name, f"cannot decode replay image {path}")
        grey = "none"
        if image.ndim == 3:
            image = cv2.cvtColor(
                image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            )
            grey = GREY_CONVERSION  # recorded: the stored image no longer shows it was colour
        return Frame(
            image=np.ascontiguousarray(image),
            camera=self.name,
            frame_id=frame_id,
            timestamp_ns=timestamp_ns,
            meta={"path": str(path), "grey_conversion": grey},
        )
