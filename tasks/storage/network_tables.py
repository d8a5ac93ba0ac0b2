"""The network stages' tables as the core's objects and back: the interior orientation
(`network_interior`), the image points and the distances that `network_import` stores and
`network_adjust` and the AICON export read.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from ivmp_core.photogrammetry.aicon_format import Distance, ImagePoints
from ivmp_core.photogrammetry.photogrammetric_camera import INTERIOR_NAMES, PhotogrammetricCamera
from tasks.storage.schemas import NETWORK_INTERIOR

_SENSOR = ("r0", "sensor_width", "sensor_height", "width_px", "height_px")


def interior_table(
    camera: PhotogrammetricCamera, sigma: Mapping[str, float] | None = None
) -> pd.DataFrame:
    sigma = sigma or {}
    rows = [
        (camera.camera_id, name, float(v), sigma.get(name, np.nan), name in camera.free)
        for name, v in zip(INTERIOR_NAMES, camera.values, strict=True)
    ]
    extra = (
        camera.r0_mm,
        camera.sensor_width_mm,
        camera.sensor_height_mm,
        camera.width_px,
        camera.height_px,
    )
    rows += [
        (camera.camera_id, name, float(v), np.nan, False)
        for name, v in zip(_SENSOR, extra, strict=True)
    ]
    return pd.DataFrame(rows, columns=NETWORK_INTERIOR.column_names)


def camera_from_table(df: pd.DataFrame, free: tuple[str, ...]) -> PhotogrammetricCamera:
    value = dict(zip(df["parameter"], df["value"], strict=True))
    return PhotogrammetricCamera(
        int(df["camera_id"].iloc[0]),
        np.array([value[n] for n in INTERIOR_NAMES]),
        value["r0"],
        value["sensor_width"],
        value["sensor_height"],
        int(value["width_px"]),
        int(value["height_px"]),
        tuple(n for n in INTERIOR_NAMES if n in free),
    )


def points_from_table(df: pd.DataFrame, name: str) -> ImagePoints:
    return ImagePoints(
        df["image_id"].to_numpy(np.int64),
        df["point_id"].to_numpy(np.int64),
        df["camera_id"].to_numpy(np.int64),
        df[["x_mm", "y_mm"]].to_numpy(float),
        df["line"].to_numpy(int),
        name,
    )


def distances_from_table(df: pd.DataFrame) -> list[Distance]:
    ints = df[["distance_id", "point_a", "point_b", "line"]].to_numpy(np.int64)
    floats = df[["length_mm", "sigma_mm"]].to_numpy(float)
    return [
        Distance(int(i[0]), str(label), int(i[1]), int(i[2]), float(f[0]), float(f[1]), int(i[3]))
        for i, f, label in zip(ints, floats, df["label"], strict=True)
    ]
