"""Stage `extract`: target centres, ellipses, sigmas and code IDs in every image.

Reads: `images.parquet` of the upstream `acquire` stage and the image files it lists.
Writes: `observations.parquet` (one row per target per image, schema OBSERVATIONS),
`extraction_status.parquet` (one row per image: counts, rejections and uncoded rings by reason,
or the one-line error that stopped it; the other images go on) and `extract_summary.json` (the
run's code family: `ivmp_core.targets.family_choice.FamilyChoice.as_dict`, with which family
``auto`` chose and why). Per-image work is a Prefect task mapped over the images on the flow's
task runner (`tasks.parallel.fan_out.map_items`: threads, processes or a Dask cluster); extraction is
deterministic per image, and the family decision is taken from all images once they are done,
so the tables are bit-identical whatever the runner.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.targets.code_consistency import demote_inconsistent
from ivmp_core.targets.detection import (
    Extraction,
    ExtractionParams,
    empty_targets_table,
    extract_targets,
)
from ivmp_core.targets.family_choice import FamilyChoice, choose_family
from tasks.parallel import compute_pool
from tasks.parallel.fan_out import ItemWork, map_items
from tasks.progress import Progress
from tasks.sources.image_files import read_image
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.schemas import EXTRACTION_STATUS, IMAGES, OBSERVATIONS
from tasks.storage.store import StageRef, StageWriter, Store

SPEC = StageSpec("extract", 3)
SUMMARY_FILE = "extract_summary.json"
_FAMILY_PREFIX = "_family:"


def extract_image_file(
    path: Path | str, params: ExtractionParams
) -> tuple[Extraction | None, str | None, float, float]:
    """(targets found or None, one-line error or None, wall s, CPU s) for one image file."""
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        found, error = extract_targets(read_image(path), params), None
    except InputError as exc:
        found, error = None, str(exc)
    return found, error, time.perf_counter() - t0, time.thread_time() - c0


def extract_file(
    path: Path | str, params: ExtractionParams
) -> tuple[pd.DataFrame, str | None, float, float]:
    """(targets, error or None, wall s, CPU s) for one image; a bad file is an error, not a crash."""
    found, error, seconds, cpu_seconds = extract_image_file(path, params)
    return (found.targets if found else empty_targets_table()), error, seconds, cpu_seconds


def extract_image(image: tuple[str, str], params: ExtractionParams) -> tuple[pd.DataFrame, dict]:
    """One image (path, image_id): its targets (with image_id; one ``_family:NAME`` column of
    code IDs per family read when ``params.code_family`` is set) and its status row."""
    path, image_id = image
    found, error, seconds, cpu_seconds = compute_pool.run(extract_image_file, path, params)
    targets = found.targets if found else empty_targets_table()
    families = (found.family_codes or {}) if found else {}
    targets = targets.assign(
        image_id=image_id, **{_FAMILY_PREFIX + n: codes for n, codes in families.items()}
    )
    status = {
        "image_id": image_id,
        "n_targets": len(targets),
        "n_coded": int(targets["code_id"].notna().sum()),
        "grey_conversion": found.grey_conversion if found else None,
        "n_too_large": found.n_too_large if found else 0,
        "error": error,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "n_uncoded": int(targets["code_id"].isna().sum()),
        "code_family": found.code_family if found else None,
        "rejected": json.dumps(found.rejected, sort_keys=True) if found else None,
        "uncoded_reasons": json.dumps(found.uncoded or {}, sort_keys=True) if found else None,
    }
    return targets, status


EXTRACT_IMAGE = ItemWork(extract_image, name="extract-image", run_name="extract-{image[1]}")


def apply_family_choice(
    results: list[tuple[pd.DataFrame, dict]], requested: str | None
) -> tuple[list[tuple[pd.DataFrame, dict]], FamilyChoice]:
    """The run's family (`choose_family` over the processed images), its code IDs put in
    ``code_id`` of every image and the ``_family:`` columns dropped."""
    done = [(t, s) for t, s in results if s["error"] is None]
    per_image: list[dict[str, object]] = [
        {
            str(c)[len(_FAMILY_PREFIX) :]: t[c].tolist()
            for c in t.columns
            if str(c).startswith(_FAMILY_PREFIX)
        }
        for t, _ in done
    ]
    choice = choose_family(per_image, requested, len(results))
    if choice.family is None:  # a single family read: the images say which
        family = next((s["code_family"] for _, s in done if s["code_family"]), None)
        choice = FamilyChoice(family, requested, reason=choice.reason)
    out = []
    for targets, status in results:
        column = _FAMILY_PREFIX + str(choice.family)
        if column in targets.columns:
            targets = targets.assign(code_id=targets[column].astype("Int64"))
        targets = targets.drop(columns=[c for c in targets if str(c).startswith(_FAMILY_PREFIX)])
        if status["error"] is None:
            status = dict(
                status,
                n_coded=int(targets["code_id"].notna().sum()),
                n_uncoded=int(targets["code_id"].isna().sum()),
                code_family=choice.family,
            )
        out.append((targets, status))
    return out, choice


def cross_check(
    results: list[tuple[pd.DataFrame, dict]],
) -> tuple[list[tuple[pd.DataFrame, dict]], dict]:
    """Numbers that do not map onto the same target in the other images (a ring half hidden by
    something as dark as the target's black, read as another valid word) or read twice in one
    image lose their number (`ivmp_core.targets.code_consistency.demote_inconsistent`); the
    status rows count them under ``"inconsistent across images"``."""
    sizes = [len(t) for t, _ in results]
    if not sum(sizes):
        return results, {"pairs": 0}
    obs = pd.concat([t for t, _ in results], ignore_index=True)
    checked, check = demote_inconsistent(obs)
    lost = obs["code_id"].notna() & checked["code_id"].isna()
    out, start = [], 0
    for (targets, status), n in zip(results, sizes, strict=True):
        part = checked.iloc[start : start + n]
        k = int(lost.iloc[start : start + n].sum())
        start += n
        if k:
            targets = targets.assign(code_id=part["code_id"].astype("Int64").array)
            reasons = json.loads(status["uncoded_reasons"] or "{}")
            reasons["inconsistent across images"] = k
            status = dict(
                status,
                n_coded=int(targets["code_id"].notna().sum()),
                n_uncoded=int(targets["code_id"].isna().sum()),
                uncoded_reasons=json.dumps(reasons, sort_keys=True),
            )
        out.append((targets, status))
    report = {
        "pairs": check.pairs,
        "numbers": check.n_numbers,
        "decodes": check.n_observations,
        "off_plane": list(check.off_plane),
        "demoted": [
            list(x)
            for x in sorted(set(check.suspect) | set(check.duplicates) | set(check.unconfirmed))
        ],
    }
    return out, report


def _compute(
    writer: StageWriter, params: ExtractionParams, inputs: dict[str, StageRef], store: Store
) -> None:
    acquire = inputs["acquire"]
    images = store.read_table(acquire, IMAGES)
    paths = [str(Path(acquire.dir) / p) for p in images["path"]]
    results = map_items(
        EXTRACT_IMAGE,
        list(zip(paths, images["image_id"], strict=True)),
        params,
        progress=Progress("extract", len(paths), unit="image"),
    )
    results, choice = apply_family_choice(results, params.code_family)
    summary = choice.as_dict()
    if params.code_family is not None:
        results, summary["consistency"] = cross_check(results)
    if params.code_family is not None:
        scores = ", ".join(f"{n} {k}" for n, k in choice.scores.items())
        same = f" (decodes as {', '.join(choice.equivalent)})" if choice.equivalent else ""
        print(
            f"extract: code family {choice.family}{same}: {choice.reason}; "
            f"consistent decodes {scores}",
            file=sys.stderr,
            flush=True,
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
    writer.write_json(SUMMARY_FILE, summary)


def run(
    store_root: str, params: ExtractionParams, inputs: dict[str, StageRef], refresh: bool = False
) -> StageResult:
    try:
        return run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh)
    except InputError as exc:  # the CLI's one line names the stage that refused the input
        raise InputError(f"stage {SPEC.name}: {exc}") from None
