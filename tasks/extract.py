"""Stage `extract`: target centres, ellipses, sigmas and code IDs in every image.

Reads: `images.parquet` of the upstream `acquire` stage and the image files it lists.
Writes: `observations.parquet` (one row per target per image, schema OBSERVATIONS) and
`extraction_status.parquet` (one row per image: counts, or the one-line error that stopped it;
the other images go on). Per-image work is a Prefect task mapped over the images on the flow's
task runner (`tasks.fan_out.map_items`: threads, processes or a Dask cluster); extraction is
deterministic per image, so the tables are bit-identical whatever the runner.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from prefect import task

from ivmp_core.errors import InputError
from ivmp_core.targets.detection import ExtractionParams, empty_targets_table
from tasks import compute_pool
from tasks.cpu_work import extract_image_file
from tasks.fan_out import map_items
from tasks.progress import Progress
from tasks.schemas import EXTRACTION_STATUS, IMAGES, OBSERVATIONS
from tasks.stage import StageResult, StageSpec, run_stage, stage_task_options
from tasks.store import StageRef, StageWriter, Store

SPEC = StageSpec("extract", 1)


def extract_file(
    path: Path | str, params: ExtractionParams
) -> tuple[pd.DataFrame, str | None, float, float]:
    """(targets, error or None, wall s, CPU s) for one image; a bad file is an error, not a crash."""
    found, error, seconds, cpu_seconds = extract_image_file(path, params)
    return (found.targets if found else empty_targets_table()), error, seconds, cpu_seconds


@task(name="extract-image", task_run_name="extract-{image[1]}")
def extract_image_task(
    image: tuple[str, str], params: ExtractionParams
) -> tuple[pd.DataFrame, dict]:
    """One image (path, image_id): its targets (with image_id) and its status row."""
    path, image_id = image
    found, error, seconds, cpu_seconds = compute_pool.run(extract_image_file, path, params)
    targets = found.targets if found else empty_targets_table()
    status = {
        "image_id": image_id,
        "n_targets": len(targets),
        "n_coded": int(targets["code_id"].notna().sum()),
        "grey_conversion": found.grey_conversion if found else None,
        "n_too_large": found.n_too_large if found else 0,
        "error": error,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
    }
    return targets.assign(image_id=image_id), status


def _compute(
    writer: StageWriter, params: ExtractionParams, inputs: dict[str, StageRef], store: Store
) -> None:
    acquire = inputs["acquire"]
    images = store.read_table(acquire, IMAGES)
    paths = [str(Path(acquire.dir) / p) for p in images["path"]]
    results = map_items(
        extract_image_task,
        list(zip(paths, images["image_id"], strict=True)),
        params,
        progress=Progress("extract", len(paths), unit="image"),
    )
    tables = [t for t, _ in results if len(t)]
    obs = (
        pd.concat(tables, ignore_index=True)
        if tables
        else empty_targets_table().assign(image_id="")
    )
    writer.write_table(OBSERVATIONS, obs[OBSERVATIONS.column_names])
    statuses = [s for _, s in results]
    if "grey_conversion" in images.columns:  # a colour replay file was made grey on acquisition
        upstream = dict(zip(images["image_id"], images["grey_conversion"], strict=True))
        for status in statuses:
            if status["grey_conversion"] == "none" and upstream.get(status["image_id"]) != "none":
                status["grey_conversion"] = str(upstream[status["image_id"]])
    writer.write_table(
        EXTRACTION_STATUS, pd.DataFrame(statuses, columns=EXTRACTION_STATUS.column_names)
    )


@task(**stage_task_options(SPEC))
def extract_task(
    store_root: str, params: ExtractionParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    try:
        return run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh)
    except InputError as exc:  # the CLI's one line names the stage that refused the input
        raise InputError(f"stage {SPEC.name}: {exc}") from None
