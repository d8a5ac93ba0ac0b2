"""`[report]` parameters, apart from `tasks.stage_params` so that `ivmp flatness` (whose
configuration names them) does not import the device and imaging models to read a point file."""

from __future__ import annotations

from pydantic import Field

from ivmp_core.flatness.conformance import DecisionRule
from ivmp_core.params import Params


class ReportParams(Params):
    """`[report]`: the inspection report. Without `tolerance_mm` the verdict says so (never pass)."""

    title: str = Field(default="IVMP flatness inspection", min_length=1, max_length=200)
    tolerance_mm: float | None = Field(default=None, gt=0.0, le=1000.0, allow_inf_nan=False)
    decision_rule: DecisionRule = Field(
        default="iso14253-1",
        description="iso14253-1 (uncertainty against the claim) | simple-acceptance (does not"
        " guard against a wrong PASS); see ivmp_core.flatness.conformance",
    )
    figure_dpi: int = Field(default=110, ge=50, le=300)
    max_table_rows: int = Field(default=200, ge=10, le=100_000)  # long tables are cut on the page
