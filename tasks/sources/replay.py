"""A stored acquisition replayed instead of driving devices (reprocessing past images): which
files, paired how, and copying them into the acquire stage.

The replayed files are the acquire stage's outside inputs (see `tasks.stage`): each is read once
through the stage writer, hashed as read, and refused if it no longer has the sha256 that the
stage's key records; the replay camera then serves the very bytes that were hashed.
"""

from __future__ import annotations

from typing import Literal

import pandas as pd

from devices.camera_replay import ReplayCamera
from ivmp_core.geometry.camera_model import CAMERAS
from ivmp_core.params import Params
from tasks.sources.image_files import refuse_duplicate_rows, write_image
from tasks.storage.schemas import IMAGES
from tasks.storage.store import StageWriter, sha256_file


class ReplayFile(Params):
    """One stored image to replay: where it is, what it must hash to, which camera and station."""

    path: str
    sha256: str
    camera: Literal["main", "assistant"]
    station_id: int
    frame: str | None = None  # the frame label the file was paired by (name or EXIF time)


class ExcludedFile(Params):
    """A stored image left out of a replay, and why (e.g. its frame has one camera only)."""

    path: str
    reason: str


class ReplaySource(Params):
    """A stored acquisition replayed instead of driving devices (reprocessing past images)."""

    files: tuple[ReplayFile, ...]
    excluded: tuple[ExcludedFile, ...] = ()


def replay_images(writer: StageWriter, replay: ReplaySource, image_format: str) -> None:
    """Copy stored images into the stage; each file is read once, hashed as read and checked
    against the key (the replay camera serves the very bytes that were hashed)."""
    rows = []
    for cam_name in CAMERAS:
        files = [f for f in replay.files if f.camera == cam_name]
        data = [writer.read_outside(f"{cam_name}/{f.station_id}") for f in files]
        with ReplayCamera.from_bytes(data, [f.path for f in files], cam_name) as cam:
            for f in files:
                cam.trigger()
                frame = cam.grab()
                image_id = f"s{f.station_id:03d}_{cam_name}"
                rel = f"images/{image_id}.{image_format}"
                write_image(writer.file(rel), frame.image)
                rows.append(
                    {
                        "image_id": image_id,
                        "station_id": f.station_id,
                        "camera": cam_name,
                        "path": rel,
                        "sha256": sha256_file(writer.path / rel),
                        "width_px": int(frame.image.shape[1]),
                        "height_px": int(frame.image.shape[0]),
                        "bit_depth": int(frame.image.dtype.itemsize * 8),
                        "source_path": f.path,
                        "source_sha256": f.sha256,
                        "grey_conversion": str(frame.meta.get("grey_conversion", "none")),
                    }
                )
    table = pd.DataFrame(rows).sort_values(["station_id", "camera"], ignore_index=True)
    refuse_duplicate_rows(table, "source_sha256")
    writer.write_table(IMAGES, table)
