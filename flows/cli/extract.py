"""`ivmp extract IMAGE...` (contract 7): target extraction on image files, one JSON object per
image; a bad image is reported and the others go on."""

from __future__ import annotations

import argparse

NAME = "extract"
HELP = "target extraction on image files"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--code-bits", type=int, choices=[12, 14], default=None)
    p.add_argument(
        "--code-family",
        choices=["aicon12", "aicon14", "cern14", "auto"],
        default=None,
        help="code family of the rings (default: aicon<code-bits>, 14 bits); auto = the "
        "family with the most consistent decodes over all the images given",
    )
    p.add_argument(
        "--channel",
        choices=["luma", "green", "red", "blue"],
        default="luma",
        help="how a colour image becomes grey: luma = ITU-R BT.601 0.299 R + 0.587 G + "
        "0.114 B (OpenCV's weights; default), or one colour channel",
    )
    # Colour is converted by default now; the old opt-in is accepted and changes nothing.
    p.add_argument("--to-grey", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    """Contract 7: one JSON object per image; a bad image is reported and the others go on.

    With ``--code-family`` the family is decided from all the images given
    (`ivmp_core.targets.family_choice`) before any image's codes are printed."""
    import sys
    import time

    import pandas as pd
    from pydantic import ValidationError

    from flows.cli.output import print_json
    from flows.config import format_validation_error
    from ivmp_core.errors import InputError
    from ivmp_core.targets.code_consistency import demote_inconsistent
    from ivmp_core.targets.detection import Extraction, ExtractionParams, extract_targets
    from ivmp_core.targets.family_choice import choose_family
    from tasks.progress import Progress
    from tasks.sources.image_files import read_image

    given = {"code_bits": args.code_bits, "code_family": args.code_family}
    try:
        params = ExtractionParams(
            channel=args.channel, **{k: v for k, v in given.items() if v is not None}
        )
    except ValidationError as exc:
        raise InputError(f"extract: {format_validation_error(exc)}") from None
    done: list[tuple[str, Extraction | None, str | None, float]] = []
    failed = 0
    progress = Progress("extract", len(args.images), unit="image")
    for path in args.images:
        t0 = time.perf_counter()
        found: Extraction | None = None
        error: str | None = None
        try:
            found = extract_targets(read_image(path), params)
        except InputError as exc:
            error = str(exc)
            failed += 1
            print(
                f"ivmp: error: {path}: {exc}" if path not in str(exc) else f"ivmp: error: {exc}",
                file=sys.stderr,
            )
        done.append((path, found, error, time.perf_counter() - t0))
        progress.update(len(done))
    progress.close()
    extractions = [f for _, f, _, _ in done if f is not None]
    choice = choose_family(
        [f.family_codes or {} for f in extractions], params.code_family, len(done)
    )
    if params.code_family is not None:
        same = f" (decodes as {', '.join(choice.equivalent)})" if choice.equivalent else ""
        print(f"extract: code family {choice.family}{same}: {choice.reason}", file=sys.stderr)
    tables: dict[int, pd.DataFrame] = {}
    for k, (_, found, _, _) in enumerate(done):
        if found is not None:
            codes = (found.family_codes or {}).get(str(choice.family))
            t = found.targets if codes is None else found.targets.assign(code_id=codes)
            tables[k] = t.assign(image_id=str(k))
    demoted: dict[int, int] = {}
    if params.code_family is not None and tables:
        # The run-level check of the extract stage (`tasks.stages.extract.cross_check`).
        both = pd.concat(tables.values(), ignore_index=True)
        checked, _ = demote_inconsistent(both)
        start = 0
        for k, t in tables.items():
            part = checked["code_id"].iloc[start : start + len(t)]
            demoted[k] = int(t["code_id"].notna().sum() - part.notna().sum())
            tables[k] = t.assign(code_id=part.astype("Int64").array)
            start += len(t)
    results = []
    for k, (path, found, error, seconds) in enumerate(done):
        targets = tables[k].drop(columns="image_id") if k in tables else None
        rows = (
            []
            if targets is None
            else [
                {k: (None if v is None or v != v else v) for k, v in rec.items()}
                for rec in targets.astype(object).to_dict(orient="records")
            ]
        )
        results.append(
            {
                "image": path,
                "targets": rows,
                "n_targets": len(rows),
                "n_coded": sum(r["code_id"] is not None for r in rows),
                "n_uncoded": sum(r["code_id"] is None for r in rows),
                "code_family": (choice.family or found.code_family) if found else None,
                "code_family_choice": choice.as_dict() if params.code_family else None,
                "grey_conversion": found.grey_conversion if found else None,
                "n_too_large": found.n_too_large if found else None,
                "rejected": found.rejected if found else None,
                "uncoded_reasons": (
                    dict(found.uncoded or {}, **({"inconsistent across images": demoted[k]}))
                    if demoted.get(k)
                    else found.uncoded
                )
                if found
                else None,
                "error": error,
                "seconds": round(seconds, 4),
            }
        )
        if not args.json:
            ids = sorted(r["code_id"] for r in rows if r["code_id"] is not None)
            notes = (
                []
                if found is None or found.grey_conversion == "none"
                else [f"grey = {found.grey_conversion}"]
            )
            if found is not None and found.n_too_large:
                notes.append(f"{found.n_too_large} rejected as larger than max_diameter_px")
            print(
                f"{path}: {len(rows)} targets, {len(ids)} coded {ids}"
                + "".join(f"; {n}" for n in notes)
                if error is None
                else f"{path}: not processed"
            )
    if args.json:
        print_json(results)
    return 2 if failed else 0
