"""The resolved configuration of a run: one section per configurable stage, one model per pipeline.

`--set` paths follow these sections (`flatness.de_pso.population`, `flatness.method`,
`scene.deformation.kind`, `acquire.seed`). Defaults live in the stage parameter models; TOML files
and `--set` only override them. A flatness-only (`points`) run records only what it uses.
"""

from __future__ import annotations

from ivmp_core.flatness.evaluation import FlatnessParams
from ivmp_core.params import Params
from tasks.stages.report import ReportParams


class PointsConfig(Params):
    """`ivmp flatness POINTS --store`: import, flatness, report."""

    flatness: FlatnessParams = FlatnessParams()
    report: ReportParams = ReportParams()


def inspection_config_model() -> type[Params]:
    """The inspection pipeline's model (imported on demand: it pulls in devices and imaging)."""
    from flows.inspection_config import InspectionConfig

    return InspectionConfig


def config_model(pipeline: str) -> type[Params]:
    base = pipeline.partition(":")[0]
    if base == "points":
        return PointsConfig
    if base in ("inspection", "replay", "observations"):  # observations: --simulate observations
        return inspection_config_model()
    if base == "network":
        from flows.network_config import NetworkConfig

        return NetworkConfig
    from flows.config import ConfigError

    raise ConfigError(f"unknown pipeline {pipeline!r}")
