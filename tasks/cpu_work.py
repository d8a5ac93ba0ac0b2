"""The CPU-bound bodies of per-item tasks: functions of picklable arguments, run by
`tasks.parallel.compute_pool` in a worker process or inline.

No Prefect here, so the pool's processes start on the imports the work needs. Each function is
deterministic in its arguments: where it runs never changes what it returns.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ivmp_core.calibration.board import BoardNotFound, BoardView, detect_board
from ivmp_core.errors import InputError
from ivmp_core.simulation.calibration_views import render_plate_view
from ivmp_core.targets.detection import Extraction, ExtractionParams, extract_targets
from tasks.sources.image_files import read_image

if TYPE_CHECKING:
    from ivmp_core.simulation.calibration_views import CalibrationView
    from tasks.calibrate_params import SimulatedCampaign


def extract_image_file(
    path: Path | str, params: ExtractionParams
) -> tuple[Extraction | None, str | None, float, float]:
    """(targets found or None, one-line error or None, wall s, CPU s) for one image file."""
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        found, error = extract_targets(read_image(path), params), None
    except InputError as exc:
        found, error = None, str(exc)
    return found, error, time.perf_counter() - t0, time.thread_time() - c0


def plate_view_boards(
    index: int, view: CalibrationView, campaign: SimulatedCampaign
) -> tuple[BoardView | BoardNotFound, BoardView | BoardNotFound]:
    """Plate presentation `index` at `view`: both cameras' images rendered, the plate found in each."""
    seed = int(np.random.SeedSequence([campaign.seed, 7001, index]).generate_state(1)[0])
    images = render_plate_view(campaign.cameras, campaign.plate, view, campaign.render, seed)
    board = campaign.plate.board()
    return detect_board(images["main"], board), detect_board(images["assistant"], board)
