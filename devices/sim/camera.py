"""Simulated camera: renders the scene through `ivmp_core.simulation.render` at the rig's achieved pose.

The acquisition stage reads back where the AGV, the lift and the platform actually are, turns
that into ``world_from_rig`` with `ivmp_core.geometry.kinematics.world_from_rig` and passes it to
`SimulatedCamera.set_rig_pose` on both cameras before triggering: the image then shows what a
real camera at that (slightly wrong) pose would see, and the frame's truth records the pose
used. Exposure settings scale the light (exposure time relative to 10 ms) and the gain
shrinks the full well in electrons. Each frame's noise is seeded by ``(seed, camera,
frame_id)``, so a rerun yields the same images.

With an ``executor`` (a process pool: `tasks.parallel.compute_pool`), the render starts at the trigger
and `grab` waits for it, so both cameras of a station, triggered together as the rig's trigger
line does, render at once on two cores. The image is the same with or without one.
"""

from __future__ import annotations

import collections
from concurrent.futures import BrokenExecutor, Executor, Future

import numpy as np

from devices.camera import Camera, CameraError, CameraSettings, Frame
from ivmp_core.geometry.camera_model import CameraIntrinsics, Rig
from ivmp_core.geometry.kinematics import invert
from ivmp_core.simulation.imaging import RenderParams, with_exposure
from ivmp_core.simulation.render import RenderResult, render_view
from ivmp_core.simulation.scene import Scene

REFERENCE_EXPOSURE_US = 10000.0


class SimulatedCamera(Camera):
    """Camera ``name`` ('main' or 'assistant') of ``rig`` looking at ``scene``."""

    def __init__(
        self,
        scene: Scene,
        rig: Rig,
        name: str,
        render: RenderParams | None = None,
        seed: int = 0,
        executor: Executor | None = None,
    ) -> None:
        super().__init__(name)
        self._intrinsics = rig.intrinsics(name)
        self._cam_from_rig = rig.cam_from_rig(name)
        self._scene = scene
        self._base = render or RenderParams()
        self._render = self._base
        self._seed = int(seed)
        self._camera_index = 0 if name == "main" else 1
        self._world_from_rig: np.ndarray | None = None
        self._executor = executor
        self._pending: collections.deque[tuple[int, int, np.ndarray, Future[RenderResult] | None]]
        self._pending = collections.deque()

    def set_rig_pose(self, world_from_rig: np.ndarray) -> None:
        """The rig pose (4x4, mm) that the next triggers expose at."""
        pose = np.asarray(world_from_rig, dtype=float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise CameraError(self.name, "rig pose must be a finite 4x4 transform")
        self._world_from_rig = pose.copy()

    def _open_backend(self) -> None:
        self._pending.clear()

    def _configure_backend(self, settings: CameraSettings) -> None:
        light = settings.exposure_us / REFERENCE_EXPOSURE_US
        gain = 10.0 ** (settings.gain_db / 20.0)
        exposed = with_exposure(self._base, light)
        self._render = exposed.model_copy(update={"full_well_e": self._base.full_well_e / gain})

    def _trigger_backend(self, frame_id: int, timestamp_ns: int) -> None:
        if self._world_from_rig is None:
            raise CameraError(
                self.name, "trigger before set_rig_pose(): the simulator needs the rig pose"
            )
        world_from_rig = self._world_from_rig.copy()
        job = None
        if self._executor is not None:
            job = self._executor.submit(render_view, *self._render_args(frame_id, world_from_rig))
        self._pending.append((frame_id, timestamp_ns, world_from_rig, job))

    def _render_args(
        self, frame_id: int, world_from_rig: np.ndarray
    ) -> tuple[Scene, CameraIntrinsics, np.ndarray, RenderParams, int]:
        cam_from_world = self._cam_from_rig @ invert(world_from_rig)
        seed = int(
            np.random.SeedSequence([self._seed, self._camera_index, frame_id]).generate_state(1)[0]
        )
        return self._scene, self._intrinsics, cam_from_world, self._render, seed

    def _grab_backend(self, timeout_s: float) -> Frame:
        if not self._pending:
            raise CameraError(self.name, "grab() without a pending trigger")
        frame_id, timestamp_ns, world_from_rig, job = self._pending.popleft()
        if job is None:
            result = render_view(*self._render_args(frame_id, world_from_rig))
        else:
            try:
                result = job.result()
            except BrokenExecutor:
                raise CameraError(
                    self.name, "the render worker process died (killed, or out of memory?)"
                ) from None
        return Frame(
            image=result.image,
            camera=self.name,
            frame_id=frame_id,
            timestamp_ns=timestamp_ns,
            meta={
                "truth": result.truth,
                "cam_from_world": result.cam_from_world,
                "world_from_rig": world_from_rig,
            },
        )
