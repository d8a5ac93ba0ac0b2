"""Nightly reprocessing config (configs/nightly.toml) and the rule that selects the runs to rerun.

Shared by the CLI verb (`flows/cli/nightly.py`) and the Prefect flow (`flows/nightly_flow.py`); imports
nothing heavy, so a bad config fails before Prefect is imported.
"""

from __future__ import annotations

import zoneinfo
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator

from flows.config import CONFIG_DIR, build, load_toml
from ivmp_core.params import Params

DEFAULT_CONFIG = CONFIG_DIR / "nightly.toml"
FLOW_NAME = "ivmp-nightly"
DEPLOYMENT_NAME = "nightly"
CHILD_FLOW_NAME = "ivmp-nightly-rerun"  # one stored run's rerun, run by a pool's worker
CHILD_DEPLOYMENT_NAME = "rerun"

_CRON_FIELDS = (  # (name, low, high, names)
    ("minute", 0, 59, ()),
    ("hour", 0, 23, ()),
    ("day of month", 1, 31, ()),
    ("month", 1, 12, ("jan feb mar apr may jun jul aug sep oct nov dec").split()),
    ("day of week", 0, 7, "sun mon tue wed thu fri sat".split()),
)
_CRON_ALIASES = {"@yearly", "@annually", "@monthly", "@weekly", "@daily", "@midnight", "@hourly"}


def check_cron(expr: str) -> str:
    """`expr` if it is a standard 5-field cron expression (or @daily etc.), else ValueError.

    Checked here rather than by Prefect so that a bad config fails before Prefect is imported.
    """
    if expr.strip() in _CRON_ALIASES:
        return expr.strip()
    fields = expr.split()
    if len(fields) != 5:
        raise ValueError("expected 5 fields (minute hour day month weekday)")
    for text, (name, low, high, names) in zip(fields, _CRON_FIELDS, strict=True):
        for item in text.split(","):
            rng, _, step = item.partition("/")
            bounds = [] if rng == "*" else rng.split("-")
            ok = len(bounds) <= 2 and (not step or step.isdigit() and int(step) > 0)
            for b in bounds:
                value = names.index(b.lower()) + low if b.lower() in names else b
                ok = ok and str(value).isdigit() and low <= int(value) <= high
            if not ok or (rng != "*" and not bounds):
                raise ValueError(f"bad {name} field {text!r} (range {low}-{high})")
    return expr


class NightlyTolerances(Params):
    """`[tolerances]` of configs/nightly.toml: how far a rerun may move from its parent run
    before the nightly flags it (by name, in the artifact and the flow's final state)."""

    flatness_mm: float = Field(default=0.0005, ge=0.0, le=100.0, description="|delta| exact, LSQ")
    coordinate_mm: float = Field(
        default=0.001, ge=0.0, le=1000.0, description="largest per-target |delta| per axis"
    )
    qa_gates: bool = Field(default=True, description="flag any QA gate whose verdict changes")


class NightlyConfig(Params):
    """configs/nightly.toml: schedule, selection of runs, and the rerun they get."""

    cron: str = "0 2 * * *"
    timezone: str = "UTC"
    from_stage: str = "flatness"
    select: Literal["latest"] | tuple[str, ...] = "latest"
    limit: int = Field(default=1, ge=1)
    set: tuple[str, ...] = ('flatness.method="all"',)
    tolerances: NightlyTolerances = NightlyTolerances()
    # Across machines (flows.nightly_pool, docs/nightly.md): unset `pool` reruns in-process.
    pool: str | None = Field(default=None, min_length=1, max_length=100, pattern=r"^[\w.-]+$")
    concurrency: int = Field(default=4, ge=1, le=1000, description="pool's concurrent runs")
    retries: int = Field(default=2, ge=0, le=10, description="new attempts for a crashed run")
    retry_delay_s: tuple[float, ...] = Field(
        default=(10.0, 60.0), min_length=1, description="backoff before retry i (last repeats)"
    )
    heartbeat_s: int = Field(default=30, ge=30, le=3600, description="flow-run heartbeat period")
    crash_after_s: float = Field(
        default=90.0, ge=40.0, le=86400.0, description="no heartbeat this long: Crashed"
    )
    worker_wait_s: float = Field(
        default=3600.0, ge=0.0, le=86400.0, description="fail when no worker polls this long"
    )
    note_every_s: float = Field(default=30.0, ge=1.0, le=3600.0, description="waiting note")
    timeout_s: float = Field(default=43200.0, gt=0.0, le=604800.0, description="whole night")

    @field_validator("retry_delay_s")
    @classmethod
    def _delays(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(not 0.0 <= d <= 3600.0 for d in v):
            raise ValueError("each delay must be 0-3600 s")
        return v

    @field_validator("crash_after_s")
    @classmethod
    def _crash_window(cls, v: float, info: Any) -> float:
        beat = info.data.get("heartbeat_s", 30)
        if v < 1.3 * beat:
            raise ValueError(f"must be at least 1.3 x heartbeat_s ({beat} s)")
        return v

    @field_validator("cron")
    @classmethod
    def _cron(cls, v: str) -> str:
        return check_cron(v)

    @field_validator("timezone")
    @classmethod
    def _timezone(cls, v: str) -> str:
        try:
            zoneinfo.ZoneInfo(v)
        except (zoneinfo.ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"unknown IANA time zone {v!r}") from None
        return v

    @field_validator("set")
    @classmethod
    def _sets(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        bad = [s for s in v if "=" not in s]
        if bad:
            raise ValueError(f"expected key=value, got {bad[0]!r}")
        return v


def load_nightly(path: Path | str | None) -> NightlyConfig:
    path = Path(path) if path else DEFAULT_CONFIG
    return build(NightlyConfig, load_toml(path), str(path))


def select_runs(config: NightlyConfig) -> list[str]:
    """The run ids the nightly reruns (see the module docstring for the rule)."""
    if config.select != "latest":
        return list(config.select)
    from tasks.storage.store import Store, StoreError

    store = Store()
    chosen: list[str] = []
    for run_id in reversed(store.list_runs()):  # run ids begin with their UTC time
        try:
            rec = store.read_run(run_id)
        except StoreError:
            continue
        if (
            rec.get("status") == "complete"
            and rec.get("parent_run") is None
            and ":" not in str(rec.get("pipeline"))
        ):
            chosen.append(run_id)
            if len(chosen) == config.limit:
                break
    return chosen
