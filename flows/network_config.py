"""The config of `ivmp network DIR --format aicon` (an imported target network, adjusted, its
flatness, report), the orientation's parameters, and the check of a project's files before a run starts.

Pipeline `network`: network_import (the project's files, keyed by their sha256) ->
network_orient (reconstruct from scratch) -> network_adjust (free network, photogrammetric
camera) -> flatness -> report. `--export OUT` writes the run's result in AICON's formats.
The files are parsed and checked before anything is started or stored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field

from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.params import Params
from ivmp_core.photogrammetry.aicon_network import NetworkParams
from tasks.stages.report import ReportParams


class NetworkConfig(Params):
    """`ivmp network`: the network adjustment, flatness and report sections."""

    network: NetworkParams = Field(default_factory=NetworkParams)
    flatness: FlatnessParams = FlatnessParams()
    report: ReportParams = ReportParams()


def orient_params(cfg: NetworkConfig) -> Any:
    """The network_orient stage's parameters: `[network]`'s excluded points and start."""
    from tasks.stages import network_adjust

    return network_adjust.NetworkOrientParams(
        exclude_points=cfg.network.exclude_points, start=cfg.network.start
    )


def check_project(files: dict[str, Path], config: NetworkConfig) -> None:
    """Parse and cross-check the files now: bad input fails before a run is recorded."""
    from ivmp_core.photogrammetry.aicon_format import parse_phc, parse_scale
    from ivmp_core.photogrammetry.aicon_network import network_inputs
    from ivmp_core.photogrammetry.photogrammetric_camera import parse_ior

    text = {role: path.read_text(encoding="latin-1") for role, path in files.items()}
    names = (
        files["phc"].name,
        files["ior"].name,
        files["scale"].name if "scale" in files else ".scale",
    )
    obs = parse_phc(text["phc"], names[0])
    cameras = parse_ior(text["ior"], names[1])
    distances = parse_scale(text["scale"], names[2]) if "scale" in text else []
    network_inputs(obs, cameras, distances, config.network, names)
