"""An AICON project adjusted from scratch: parse, check, orient, adjust (pure, text in)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.params import Params
from ivmp_core.photogrammetry.aicon_format import (
    Distance,
    ImagePoints,
    check_observations,
    parse_phc,
    parse_scale,
)
from ivmp_core.photogrammetry.free_network import (
    FreeNetworkParams,
    FreeNetworkResult,
    NetworkData,
    adjust_free_network,
)
from ivmp_core.photogrammetry.network_selection import build_network_data, restrict_network
from ivmp_core.photogrammetry.network_start import (
    NetworkStart,
    NetworkStartParams,
    check_connected,
    orient_network,
)
from ivmp_core.photogrammetry.photogrammetric_camera import (
    DEFAULT_FREE,
    INTERIOR_NAMES,
    PhotogrammetricCamera,
    parse_ior,
)


class NetworkParams(Params):
    """What `ivmp network` adjusts: free interior parameters, left-out points, the solver's."""

    free_interior: tuple[str, ...] = DEFAULT_FREE
    exclude_points: tuple[int, ...] = ()
    # a-priori sigma of single image points (image no., point no., sigma mm); others: adjust's
    point_sigma_mm: tuple[tuple[int, int, float], ...] = ()
    adjust: FreeNetworkParams = Field(default_factory=FreeNetworkParams)
    start: NetworkStartParams = Field(default_factory=NetworkStartParams)


@dataclass(frozen=True)
class AiconProject:
    """The files' text, by role; ``names`` the file names for error messages."""

    phc: str
    ior: str
    scale: str
    names: tuple[str, str, str] = (".phc", ".ior", ".scale")


@dataclass(frozen=True)
class NetworkOutcome:
    """Adjusted network and where it came from: ``data`` (the adjusted subset), ``rows`` (n,)
    `.phc` rows used (index into the parsed active points), ``left_out`` images with why."""

    result: FreeNetworkResult
    data: NetworkData
    rows: np.ndarray
    left_out: tuple[tuple[int, str], ...]
    start_pair: tuple[int, int]


def network_inputs(
    obs: ImagePoints,
    cameras: list[PhotogrammetricCamera],
    distances: list[Distance],
    params: NetworkParams,
    names: tuple[str, str, str],
) -> tuple[NetworkData, np.ndarray, PhotogrammetricCamera]:
    """Check parsed files against each other and index them: (data, `.phc` rows used, camera)."""
    phc_name, ior_name, scale_name = names
    unknown = [n for n in params.free_interior if n not in INTERIOR_NAMES]
    if unknown:
        raise InputError(
            f"free_interior: unknown parameter(s) {unknown}; known: {list(INTERIOR_NAMES)}"
        )
    by_id = {c.camera_id: c.with_free(params.free_interior) for c in cameras}
    bad = np.flatnonzero(~np.isin(obs.camera_id, list(by_id)))
    if len(bad):
        raise InputError(
            f"{phc_name} line {obs.line[bad[0]]}: camera {obs.camera_id[bad[0]]} is not in {ior_name} "
            f"(cameras there: {sorted(by_id)})"
        )
    if len(np.unique(obs.camera_id)) > 1:
        raise InputError(
            f"{phc_name}: several cameras ({sorted(set(obs.camera_id.tolist()))}); one is supported"
        )
    camera = by_id[int(obs.camera_id[0])]
    excluded = np.array(params.exclude_points, dtype=np.int64)
    keep = ~np.isin(obs.point_id, excluded)
    if not keep.any():
        raise InputError(f"{phc_name}: every point is excluded")
    kept = replace(
        obs,
        image_id=obs.image_id[keep],
        point_id=obs.point_id[keep],
        camera_id=obs.camera_id[keep],
        xy_mm=obs.xy_mm[keep],
        line=obs.line[keep],
    )
    check_observations(
        kept,
        [d for d in distances if not {d.point_a, d.point_b} & set(params.exclude_points)],
        scale_name,
    )
    data, rows = build_network_data(obs, distances, params.exclude_points)
    if params.point_sigma_mm:
        sigma = np.full(len(data.image_index), params.adjust.sigma_image_mm)
        img, pt = data.image_ids[data.image_index], data.point_ids[data.point_index]
        for image, point, value in params.point_sigma_mm:
            sigma[(img == image) & (pt == point)] = value
        data = replace(data, sigma_xy_mm=sigma)
    check_connected(data, phc_name, params.start.min_shared_points)
    return data, rows, camera


def adjust_aicon_project(
    project: AiconProject, params: NetworkParams | None = None, progress=None
) -> NetworkOutcome:
    """Parse and check the files, orient from scratch, adjust as a free network."""
    params = params or NetworkParams()
    phc_name, ior_name, scale_name = project.names
    cameras = parse_ior(project.ior, ior_name, params.free_interior)
    obs = parse_phc(project.phc, phc_name)
    distances = parse_scale(project.scale, scale_name) if project.scale.strip() else []
    data, rows, camera = network_inputs(obs, cameras, distances, params, project.names)
    start = orient_network(data, camera, params.start, progress)
    return adjust_from_start(data, rows, camera, start, params, progress)


def adjust_from_start(
    data, rows, camera, start: NetworkStart, params: NetworkParams, progress=None
) -> NetworkOutcome:
    """Adjust the oriented part of ``data`` from ``start``'s initial values."""
    sub, poses, points, sub_rows = restrict_network(data, start.poses, start.points)
    if len(sub.point_ids) < 4:
        raise InputError("fewer than 4 object points could be triangulated")
    result = adjust_free_network(sub, camera, poses, points, params.adjust, progress)
    return NetworkOutcome(result, sub, rows[sub_rows], start.left_out, start.start_pair)
