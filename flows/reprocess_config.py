"""`[reprocess]` of a dataset TOML (`ivmp reprocess --config FILE`): how a folder's images pair
into rig stations."""

from __future__ import annotations

import argparse
from typing import Any

from ivmp_core.params import Params


class ReprocessParams(Params):
    """`[reprocess]` of a dataset TOML: how the folder's images pair into rig stations."""

    pair: str | None = None  # regex with named groups camera and frame
    main_camera: str | None = None  # the camera group value of the main camera


def reprocess_config(args: argparse.Namespace) -> tuple[ReprocessParams, dict[str, Any]]:
    """The dataset TOML (`--config`) split into its `[reprocess]` section and the inspection
    config; command-line `--pair`/`--main-camera` win over the file."""
    from flows.config import build, load_toml

    data = load_toml(args.config) if args.config else {}
    section = data.pop("reprocess", {})
    rp = build(ReprocessParams, section, f"{args.config} [reprocess]")
    update = {k: v for k, v in (("pair", args.pair), ("main_camera", args.main_camera)) if v}
    return rp.model_copy(update=update), data
