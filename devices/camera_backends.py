"""Which camera backend a `CameraConfig` names, and building it.

Kept apart from the interface (`devices/camera.py`) so that the backends import the interface and
this module imports the backends, never the other way round. The real backends' libraries are
imported only when chosen, so the package works without the optional extras.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from devices.camera import Camera, CameraConfig
from ivmp_core.errors import InputError

if TYPE_CHECKING:
    from concurrent.futures import Executor

    from ivmp_core.geometry.camera_model import Rig
    from ivmp_core.simulation.imaging import RenderParams
    from ivmp_core.simulation.scene import Scene


def make_camera(
    config: CameraConfig,
    name: str,
    *,
    scene: Scene | None = None,
    rig: Rig | None = None,
    render: RenderParams | None = None,
    executor: Executor | None = None,
) -> Camera:
    """Build the configured backend for camera ``name`` ('main' or 'assistant' for the rig).

    The simulated backend needs ``scene`` and ``rig`` (and optionally ``render``); the replay
    backend reads ``replay_folder/replay_pattern`` (the pattern may contain ``{camera}``).
    ``executor``: where the simulated backend renders (`SimulatedCamera`); the others ignore it.
    """
    if config.backend == "sim":
        if scene is None or rig is None:
            raise InputError("the simulated camera needs the scene and the rig")
        from devices.sim.camera import SimulatedCamera

        return SimulatedCamera(scene, rig, name, render=render, seed=config.seed, executor=executor)
    if config.backend == "replay":
        if config.replay_folder is None:
            raise InputError("camera.replay_folder is required for the replay backend")
        from devices.camera_replay import ReplayCamera

        return ReplayCamera.from_folder(
            Path(config.replay_folder), config.replay_pattern.format(camera=name), name
        )
    if config.backend == "opencv":
        from devices.camera_opencv import OpenCVCamera

        return OpenCVCamera(config.opencv_source, name)
    from devices.camera_genicam import GenICamCamera

    if config.genicam_cti is None:
        raise InputError("camera.genicam_cti (path of the GenTL producer) is required for genicam")
    return GenICamCamera(config.genicam_cti, name, serial=config.genicam_serial)
