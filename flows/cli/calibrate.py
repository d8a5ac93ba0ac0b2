"""`ivmp calibrate` (contract 8): binocular calibration of the main/assistant rig from board images.

Reads the two globs, pairs the files by sorted order, decodes them (`tasks.sources.image_files`), and
hands grey arrays to `ivmp_core.calibration.binocular.calibrate_rig`. Prints a table, or with --json one
JSON object (`RigCalibration.to_dict` plus the file lists). Bad input is one line on stderr and
exit 2 (raised as InputError, turned into that line by `flows.cli.main`).
"""

from __future__ import annotations

import argparse
import glob
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ivmp_core.errors import InputError

if TYPE_CHECKING:
    import numpy as np

NAME = "calibrate"
HELP = "binocular calibration from board images"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--main", required=True, metavar="GLOB")
    p.add_argument("--assistant", required=True, metavar="GLOB")
    p.add_argument("--board", choices=["chessboard", "circles"], required=True)
    p.add_argument("--cols", type=int, required=True)
    p.add_argument("--rows", type=int, required=True)
    p.add_argument("--spacing-mm", type=float, required=True)
    p.add_argument("--json", action="store_true")


def _expand(pattern: str, option: str) -> list[str]:
    files = sorted(p for p in glob.glob(os.path.expanduser(pattern)) if Path(p).is_file())
    if not files:
        raise InputError(f"{option} {pattern!r} matches no file")
    return files


def _grey(path: str) -> np.ndarray:
    from tasks.sources.image_files import read_image, to_grey

    image = read_image(path)
    if image.ndim == 3 and image.shape[2] > 1:
        image = to_grey(image)
    return image


def _check_sizes(files: list[str], images: list[np.ndarray], camera: str) -> None:
    """Name the first image whose size differs from the camera's first (the core's message
    cannot name files)."""
    h, w = images[0].shape[:2]
    for path, im in zip(files, images, strict=True):
        if im.shape[:2] != (h, w):
            raise InputError(
                f"{camera} image {path} is {im.shape[1]} x {im.shape[0]} px but {files[0]} is "
                f"{w} x {h} px: all images of one camera must have the same size"
            )


def run(args: argparse.Namespace) -> int:
    from flows.cli.output import print_json
    from ivmp_core.calibration.binocular import calibrate_rig
    from ivmp_core.calibration.board import check_board_args

    board = check_board_args(args.board, args.cols, args.rows, args.spacing_mm)
    main_files = _expand(args.main, "--main")
    assistant_files = _expand(args.assistant, "--assistant")
    if len(main_files) != len(assistant_files):
        raise InputError(
            f"--main matches {len(main_files)} files but --assistant matches "
            f"{len(assistant_files)}: images are paired by sorted order, so the counts must agree"
        )
    if [Path(p).resolve() for p in main_files] == [Path(p).resolve() for p in assistant_files]:
        raise InputError("--main and --assistant match the same files: give each camera's images")
    main_images = [_grey(p) for p in main_files]
    assistant_images = [_grey(p) for p in assistant_files]
    _check_sizes(main_files, main_images, "main")
    _check_sizes(assistant_files, assistant_images, "assistant")
    names = [
        f"{Path(m).name}|{Path(a).name}" for m, a in zip(main_files, assistant_files, strict=True)
    ]
    result = calibrate_rig(main_images, assistant_images, board, names=names)
    out = result.to_dict()
    out["main"]["files"] = main_files
    out["assistant"]["files"] = assistant_files
    if args.json:
        print_json(out)
    else:
        _print_table(out)
    return 0


def _print_table(r: dict[str, Any]) -> None:
    b = r["board"]
    print(
        f"board                {b['kind']} {b['cols']} x {b['rows']}, spacing {b['spacing_mm']:g} mm"
    )
    print(
        f"pairs                {r['pairs_used']} used, {len(r['pairs_rejected'])} rejected; "
        f"refinement {r['refinement']}"
    )
    ecc = r.get("eccentricity_correction") or {}
    if ecc.get("applied"):
        m = ecc["main"]
        print(
            f"eccentricity         corrected ({ecc['passes']} passes): dot diameter "
            f"{m['dot_diameter_mm']:.2f} mm measured, bias median {m['bias_px_median']:.3f} px, "
            f"max {m['bias_px_max']:.3f} px (main)"
        )
    else:
        print(f"eccentricity         not corrected: {ecc.get('reason', 'unknown')}")
    for cam in ("main", "assistant"):
        c, s = r[cam], r[cam]["std"]
        print(
            f"{cam:<10} "
            + "  ".join(f"{n} {c[n]:10.3f} ± {s[n]:.3f}" for n in ("fx", "fy", "cx", "cy"))
            + " px"
        )
        print(f"{'':<10} dist (k1 k2 p1 p2 k3) " + " ".join(f"{d:+.5f}" for d in c["dist"]))
        m = c["mono"]
        print(
            f"{'':<10} mono: fx {m['fx']:.3f}  fy {m['fy']:.3f}  cx {m['cx']:.3f}  "
            f"cy {m['cy']:.3f} px, rms {m['rms_px']:.3f} px over {m['n_views']} views"
        )
    x = r["assistant_from_main"]
    print(
        "assistant_from_main  t "
        + " ".join(f"{v:+.3f} ± {s:.3f}" for v, s in zip(x["t_mm"], x["t_mm_std"], strict=True))
        + f" mm   rotation {x['rotation_angle_deg']:.4f} deg"
    )
    for row in x["R"]:
        print("                     R " + " ".join(f"{v:+.8f}" for v in row))
    print(f"baseline             {r['baseline_mm']:.3f} ± {r['baseline_mm_std']:.3f} mm")
    print(
        f"rms (stereo)         {r['rms_px']:.3f} px   epipolar rms {r['epipolar_rms_px']:.3f} px   "
        f"single-pair rotation scatter {x['pair_rotation_deg_rms']:.3f} deg"
    )
    for name, e in r["per_pair_rms_px"].items():
        print(f"  {name:<44} main {e['main']:.3f}  assistant {e['assistant']:.3f} px")
    for rej in r["pairs_rejected"]:
        print(f"  rejected {rej['pair']}: {rej['reason']}")
    print(f"pixel convention     {r['pixel_convention']}")
