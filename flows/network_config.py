"""The config of `ivmp network DIR --format aicon` (an imported target network, adjusted, its
flatness, report), its pipeline, and the check of a project's files before a run starts.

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
from tasks.report_params import ReportParams


class NetworkConfig(Params):
    """`ivmp network`: the network adjustment, flatness and report sections."""

    network: NetworkParams = Field(default_factory=NetworkParams)
    flatness: FlatnessParams = FlatnessParams()
    report: ReportParams = ReportParams()


def network_pipeline() -> tuple[Any, ...]:
    # imported here: Prefect must not load before `use_server` has set its API URL
    from flows.step import Step
    from tasks import flatness as flatness_stage
    from tasks import network_adjust, network_import
    from tasks import report as report_stage

    return (
        Step(
            network_import.SPEC,
            network_import.network_import_task,
            lambda cfg, src: network_import.NetworkSource(**src["network"]),
            runtime=lambda src: {"paths": src["network_paths"]},
        ),
        Step(
            network_adjust.ORIENT_SPEC,
            network_adjust.network_orient_task,
            lambda cfg, src: network_adjust.NetworkOrientParams(
                exclude_points=cfg.network.exclude_points, start=cfg.network.start
            ),
            inputs=("network_import",),
        ),
        Step(
            network_adjust.ADJUST_SPEC,
            network_adjust.network_adjust_task,
            lambda cfg, src: cfg.network,
            inputs=("network_import", "network_orient"),
        ),
        Step(
            flatness_stage.SPEC,
            flatness_stage.flatness_task,
            lambda cfg, src: cfg.flatness,
            inputs=("network_adjust",),
        ),
        Step(
            report_stage.SPEC,
            report_stage.report_task,
            report_stage.stage_params,
            inputs=("network_adjust", "flatness"),
        ),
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
