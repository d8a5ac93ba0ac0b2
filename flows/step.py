"""One step of a pipeline: a stage, its Prefect task, and how its parameters and inputs are found.

Its own module so that the pipeline declarations (`flows/pipelines.py`) and the flow that runs
them (`flows/pipeline_flow.py`) import it without importing each other.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from ivmp_core.params import Params
from tasks.stage import StageSpec


@dataclass(frozen=True)
class Step:
    spec: StageSpec
    task: Any  # a Prefect Task whose signature is (store_root, params, inputs, refresh, **runtime)
    params: Callable[[Any, Mapping[str, Any]], Params]
    inputs: tuple[str, ...] = ()
    runtime: Callable[[Mapping[str, Any]], dict[str, Any]] = field(default=lambda source: {})

    @property
    def name(self) -> str:
        return self.spec.name
