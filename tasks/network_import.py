"""Stage `network_import`: an AICON 3D Studio project's observations as a run's first stage.

Reads the project's `.phc` (image points), `.ior` (camera: initial values) and `.scale`
(distances) — never its `.obc`/`.eor`, which are AICON's results. Writes
`network_image_points.parquet`, `network_distances.parquet`, `network_interior.parquet`.
The key holds the three files' sha256 (like the `points` stage), not their paths.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from prefect import task

from ivmp_core.photogrammetry.aicon_format import Distance, ImagePoints, parse_phc, parse_scale
from ivmp_core.photogrammetry.photogrammetric_camera import (
    INTERIOR_NAMES,
    PhotogrammetricCamera,
    parse_ior,
)
from tasks.network_files import ROLES, NetworkSource, project_files, source_params
from tasks.schemas import NETWORK_DISTANCES, NETWORK_IMAGE_POINTS, NETWORK_INTERIOR
from tasks.stage import StageResult, StageSpec, run_stage, stage_task_options
from tasks.store import OutsideInput, StageRef, StageWriter, Store

_SENSOR = ("r0", "sensor_width", "sensor_height", "width_px", "height_px")


def _outside(params: Any, runtime: Mapping[str, Any]) -> list[OutsideInput]:
    paths = runtime["paths"]
    return [
        OutsideInput(f"{role}_file", str(paths[role]), getattr(params, f"{role}_sha256"))
        for role in ROLES
        if role in paths
    ]


SPEC = StageSpec("network_import", 1, outside=_outside)


def _text(data: bytes) -> str:
    return data.decode("latin-1")  # AICON writes Windows code pages; the numbers are ASCII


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


def _compute(
    writer: StageWriter,
    params: NetworkSource,
    inputs: dict[str, StageRef],
    store: Store,
    *,
    paths: Mapping[str, str],
) -> None:
    names = {role: Path(p).name for role, p in paths.items()}
    obs = parse_phc(_text(writer.read_outside("phc_file")), names["phc"])
    cameras = parse_ior(_text(writer.read_outside("ior_file")), names["ior"])
    distances = (
        parse_scale(_text(writer.read_outside("scale_file")), names["scale"])
        if "scale" in paths
        else []
    )
    writer.write_table(
        NETWORK_IMAGE_POINTS,
        pd.DataFrame(
            {
                "image_id": obs.image_id,
                "point_id": obs.point_id,
                "camera_id": obs.camera_id,
                "x_mm": obs.xy_mm[:, 0],
                "y_mm": obs.xy_mm[:, 1],
                "line": obs.line,
            }
        ),
    )
    writer.write_table(
        NETWORK_DISTANCES,
        pd.DataFrame(
            [
                (
                    d.distance_id,
                    d.label,
                    d.point_a,
                    d.point_b,
                    d.length_mm,
                    d.sigma_mm,
                    np.nan,
                    d.line,
                )
                for d in distances
            ],
            columns=NETWORK_DISTANCES.column_names,
        ),
    )
    writer.write_table(
        NETWORK_INTERIOR, pd.concat([interior_table(c) for c in cameras], ignore_index=True)
    )
    writer.write_json("files.json", {role: names[role] for role in paths})


@task(**stage_task_options(SPEC))
def network_import_task(
    store_root: str,
    params: NetworkSource,
    inputs: dict[str, StageRef],
    refresh: bool = False,
    paths: Mapping[str, str] | None = None,
) -> StageResult:
    return run_stage(
        Store(store_root), SPEC, params, inputs, _compute, refresh=refresh, paths=paths or {}
    )


__all__ = ["SPEC", "NetworkSource", "network_import_task", "project_files", "source_params"]
