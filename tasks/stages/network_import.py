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

from ivmp_core.photogrammetry.aicon_format import parse_phc, parse_scale
from ivmp_core.photogrammetry.photogrammetric_camera import (
    parse_ior,
)
from tasks.sources.network_files import ROLES, NetworkSource, project_files, source_params
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.network_tables import interior_table
from tasks.storage.schemas import NETWORK_DISTANCES, NETWORK_IMAGE_POINTS, NETWORK_INTERIOR
from tasks.storage.store import OutsideInput, StageRef, StageWriter, Store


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


def run(
    store_root: str,
    params: NetworkSource,
    inputs: dict[str, StageRef],
    refresh: bool = False,
    paths: Mapping[str, str] | None = None,
) -> StageResult:
    return run_stage(
        Store(store_root), SPEC, params, inputs, _compute, refresh=refresh, paths=paths or {}
    )


__all__ = ["SPEC", "NetworkSource", "run", "project_files", "source_params"]
