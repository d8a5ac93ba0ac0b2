"""The truth tables of a simulated scene, written by the acquisition stages that simulate one.

Both the rendered acquisition (`tasks.stages.acquire`) and the observation-level one (`tasks.stages.observe`)
record the scene's designed + deformed target centres and its scale bars in their own stage
directory; tests, benches and the report's labelled simulation check read them, no processing
stage does.
"""

from __future__ import annotations

from typing import Any

from tasks.storage.schemas import TRUTH_SCALE_BARS, TRUTH_TARGETS
from tasks.storage.store import StageWriter


def write_scene_truth(writer: StageWriter, scene: Any) -> None:
    """`truth_targets` and `truth_scale_bars` of `scene` (an `ivmp_core.simulation` scene),
    target ids as strings like every other table's."""
    targets = scene.truth_targets()
    writer.write_table(TRUTH_TARGETS, targets.assign(target_id=targets["target_id"].astype(str)))
    bars = scene.scale_bars_table()
    writer.write_table(
        TRUTH_SCALE_BARS,
        bars.assign(
            target_id_a=bars["target_id_a"].astype(str), target_id_b=bars["target_id_b"].astype(str)
        ),
    )
