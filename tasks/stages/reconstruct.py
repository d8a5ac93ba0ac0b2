"""Stage `reconstruct`: stations registered from coded targets, uncoded targets matched.

Reads: `observations.parquet` (extract; row position = obs_index), `images.parquet` (acquire:
image_id, station_id, camera, size) and the processing rig (`calibrate`'s `rig.json`, never the
simulator's cameras). Calls `ivmp_core.photogrammetry.reconstruction.reconstruct`.
Writes: `recon_poses.parquet` (one row per station: registered or the reason it is not),
`tracks.parquet` (observation -> target, and how it was found), `recon_points.parquet`,
`match_log.parquet` (uncoded observations left unmatched, with the reason),
`reconstruct_summary.json`, and the model in COLMAP's own formats: `colmap/` (binary
cameras/images/points3D/rigs/frames .bin) and `colmap_text/` (the same as .txt), which COLMAP's
GUI opens (File > Import model).
"""

from __future__ import annotations

import sys
from typing import Any

from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams
from ivmp_core.photogrammetry.reconstruction import reconstruct
from tasks.self_calibration import (
    INITIAL_RIG_FILE,
    bootstrapped_rig,
    rig_json,
    self_calibration_of,
    with_station_relative_pose,
)
from tasks.stage import StageResult, StageSpec, run_stage_naming_errors
from tasks.storage.schemas import MATCH_LOG, RECON_POINTS, RECON_POSES, TRACKS
from tasks.storage.stage_outputs import read_rig, stage_inputs
from tasks.storage.store import StageRef, StageWriter, Store

# 2 resection, 3 rough rigs, 4 split tracks, 5 off-rig images, 6 self-calibration matches
# with the rig of a first self-calibrating pass (bootstrapped_rig), 7 that pass runs adjust
# v13's solve (principal point held in its first round: rendered self demo seed 111's pass
# had diverged and left the nominal rig)
SPEC = StageSpec("reconstruct", 7)


def _summary(result: Any) -> dict[str, Any]:
    poses, tracks, points = result.poses, result.tracks, result.points
    unregistered = poses[~poses["registered"]]
    return {
        "n_stations": int(len(poses)),
        "n_registered": int(poses["registered"].sum()),
        "unregistered": {
            str(int(r.station_id)): str(r.reason) for r in unregistered.itertuples(index=False)
        },
        "n_points": int(len(points)),
        "n_coded_points": int(points["coded"].sum()),
        "n_split_tracks_joined": int(result.summary.get("n_split_tracks_joined", 0)),
        "n_tracks_rows": int(len(tracks)),
        "tracks_by_how": {str(k): int(v) for k, v in tracks["how"].value_counts().items()},
        "n_unmatched_logged": int(len(result.match_log)),
        "first_skipped": result.summary.get("first_skipped", {}),
        "images_off_rig": result.summary.get("images_off_rig", {}),
        "pairing_suspects": result.summary.get("pairing_suspects", {}),
        "pairing_hint": result.summary.get("pairing_hint"),
    }


def _compute(
    writer: StageWriter, params: ReconstructParams, inputs: dict[str, StageRef], store: Store
) -> None:
    observations, images = stage_inputs(store, inputs)
    rig = read_rig(inputs["calibrate"].dir)
    self_params = self_calibration_of(inputs["calibrate"].dir)
    if self_params is not None:  # no calibration: the relative pose from the stations first
        rig, record = with_station_relative_pose(rig, observations, images, self_params)
        if self_params.first_pass:
            print("reconstruct: self-calibration: a first pass refines the rig", file=sys.stderr)
            rig, record["first_pass"] = bootstrapped_rig(rig, observations, images, params)
        writer.write_json(
            INITIAL_RIG_FILE,
            rig_json(rig, "self-calibration: stations' mean, refined by a first pass"),
        )
        writer.write_json("relative_pose_stations.json", record)
    result = reconstruct(observations, images, rig, params, rough_rig=self_params is not None)
    writer.write_table(RECON_POSES, result.poses)
    writer.write_table(TRACKS, result.tracks)
    writer.write_table(RECON_POINTS, result.points)
    writer.write_table(MATCH_LOG, result.match_log)
    binary, text = writer.file("colmap/.keep").parent, writer.file("colmap_text/.keep").parent
    result.model.write(str(binary))
    result.model.write_text(str(text))
    for keep in (binary / ".keep", text / ".keep"):
        keep.unlink(missing_ok=True)
    summary = _summary(result)
    writer.write_json("reconstruct_summary.json", summary)
    # Excluded stations are a result, not an error: say so where the user looks.
    for station, reason in summary["unregistered"].items():
        print(f"reconstruct: station {station} not registered: {reason}", file=sys.stderr)
    for station, rms in summary["first_skipped"].items():
        print(
            f"reconstruct: station {station} (most coded targets) does not fit the rig "
            f"(RMS {rms:.2f} px): the network starts from station {result.summary['first_station']}",
            file=sys.stderr,
        )
    for image, why in summary["images_off_rig"].items():
        print(f"reconstruct: warning: image {image}: {why}", file=sys.stderr)
    if summary["pairing_hint"]:
        print(f"reconstruct: warning: {summary['pairing_hint']}", file=sys.stderr)


def run(
    store_root: str,
    params: ReconstructParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), SPEC, params, inputs, _compute, refresh=refresh
    )
