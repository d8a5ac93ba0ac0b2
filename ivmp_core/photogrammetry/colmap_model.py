"""The agreed tables (poses, tracks, points, observations) <-> a pycolmap `Reconstruction`.

The adjustment runs from Parquet tables, so it rebuilds the pycolmap model from them rather than
trusting a pickled object: one `Frame` per registered station (rig_from_world), two `Image`s per
frame (main = reference sensor, assistant at the calibrated ``assistant_from_main``), one
`Point3D` per target with at least two observations among registered images. Pixel
coordinates cross into COLMAP's convention only through `colmap_rig.to_colmap_pixels`.

``observations`` index ``obs`` (one row per used observation) is the bridge back: it gives each
observation's pycolmap image id and point2D index next to its ``obs_index`` in the stored table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pycolmap

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.geometry.kinematics import pose_record, transform
from ivmp_core.photogrammetry.colmap_rig import (
    CAMERA_IDS,
    COLMAP_PIXEL_OFFSET_PX,
    RIG_ID,
    camera_from_colmap,
    camera_sensor,
    rig_to_colmap,
    rigid_from_colmap,
    rigid_to_colmap,
    to_colmap_pixels,
)
from ivmp_core.photogrammetry.image_intrinsics import image_intrinsics
from ivmp_core.photogrammetry.network import Network, observation_shapes

POSE_COLUMNS = ("station_id", "qw", "qx", "qy", "qz", "tx_mm", "ty_mm", "tz_mm")


@dataclass(frozen=True)
class ColmapModel:
    """A pycolmap model built from the tables, with the maps back to our labels.

    ``obs``: one row per observation in the model: obs_index int64 (row of the stored
    observations table), image_id str, station_id int64, camera str, target_id str, u_px, v_px,
    sigma_px float64 (our pixel convention), colmap_image_id int64, point2d_idx int64.
    """

    reconstruction: pycolmap.Reconstruction
    frame_of_station: dict[int, int]
    point_of_target: dict[str, int]
    obs: pd.DataFrame


def pose_matrix(row: pd.Series | dict) -> np.ndarray:
    """4x4 ``rig_from_world`` from a poses row (qw, qx, qy, qz w first; t in mm)."""
    q = np.array([row["qx"], row["qy"], row["qz"], row["qw"]], dtype=float)
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise InputError(f"station {row['station_id']}: pose quaternion {q.tolist()} is not valid")
    rot = pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()
    return transform(rot, [float(row["tx_mm"]), float(row["ty_mm"]), float(row["tz_mm"])])


def pose_row(station_id: int, rig_from_world: np.ndarray) -> dict[str, float | int]:
    """A poses row (POSE_COLUMNS) from a 4x4 ``rig_from_world``."""
    return {"station_id": int(station_id), **pose_record(rig_from_world)}


def _used_observations(
    observations: pd.DataFrame, images: pd.DataFrame, tracks: pd.DataFrame, stations: set[int]
) -> pd.DataFrame:
    if len(tracks) and (
        tracks["obs_index"].min() < 0 or tracks["obs_index"].max() >= len(observations)
    ):
        raise InputError("tracks refer to observation rows that the observations table lacks")
    if tracks["obs_index"].duplicated().any():
        raise InputError("tracks assign one observation to two targets")
    img = images.set_index("image_id")[["station_id", "camera"]]
    obs = tracks[["obs_index", "target_id"]].copy()
    obs["target_id"] = obs["target_id"].astype(str)
    rows = observations.iloc[obs["obs_index"].to_numpy()]
    obs["image_id"] = rows["image_id"].to_numpy()
    unknown = set(obs["image_id"]) - set(img.index)
    if unknown:
        raise InputError(f"observations of images not in the images table: {sorted(unknown)[:5]}")
    obs["station_id"] = img.loc[obs["image_id"], "station_id"].to_numpy(dtype=np.int64)
    obs["camera"] = img.loc[obs["image_id"], "camera"].to_numpy()
    obs["u_px"] = rows["u_px"].to_numpy(dtype=float)
    obs["v_px"] = rows["v_px"].to_numpy(dtype=float)
    obs["sigma_px"] = rows["sigma_px"].to_numpy(dtype=float)
    for name in COVARIANCE_COLUMNS:  # extraction's 2x2 centre covariance, where it is known
        obs[name] = rows[name].to_numpy(dtype=float) if name in rows else np.nan
    uv_ok = np.isfinite(obs[["u_px", "v_px"]].to_numpy()).all(axis=1)
    bad = ~(uv_ok & (obs["sigma_px"].to_numpy() > 0))
    if bad.any():
        first = int(obs["obs_index"].to_numpy()[bad][0])
        raise InputError(f"observation row {first}: u_px, v_px not finite or sigma_px <= 0")
    obs = obs[obs["station_id"].isin(stations)]
    if obs.duplicated(["image_id", "target_id"]).any():
        dup = obs[obs.duplicated(["image_id", "target_id"])].iloc[0]
        raise InputError(f"target {dup['target_id']} is matched twice in image {dup['image_id']}")
    return obs.sort_values("obs_index").reset_index(drop=True)


def build_model(
    rig: Rig,
    images: pd.DataFrame,
    poses: pd.DataFrame,
    tracks: pd.DataFrame,
    points: pd.DataFrame,
    observations: pd.DataFrame,
    min_rays: int = 2,
) -> ColmapModel:
    """A pycolmap Reconstruction of the registered stations, matched observations and points.

    Args:
        rig: calibrated rig (cameras `CAMERA_IDS`, rig `RIG_ID`).
        images: image_id, station_id, camera.
        poses: station_id, registered, qw..tz_mm (rig_from_world, mm); unregistered rows skipped.
        tracks: obs_index, target_id (observation row -> target).
        points: target_id, x_mm, y_mm, z_mm initial positions.
        observations: the OBSERVATIONS table (u_px, v_px, sigma_px used).
        min_rays: a target observed fewer times is left out of the model.
    """
    reg = poses[poses["registered"].astype(bool)] if "registered" in poses else poses
    if reg.empty:
        raise InputError("no registered station to adjust")
    pts = points.assign(target_id=points["target_id"].astype(str)).set_index("target_id")
    obs = _used_observations(observations, images, tracks, set(reg["station_id"].astype(int)))
    obs = obs[obs["target_id"].isin(pts.index)]
    counts = obs.groupby("target_id")["obs_index"].transform("size")
    obs = obs[counts >= min_rays].reset_index(drop=True)

    rec = pycolmap.Reconstruction()
    crig = rig_to_colmap(rig)
    for cam in crig.cameras.values():
        rec.add_camera(cam)
    rec.add_rig(crig.rig)
    # Plain arrays from here on: pandas indexing per image/point cost seconds.
    obs_image = obs["image_id"].to_numpy()
    obs_uv = to_colmap_pixels(obs[["u_px", "v_px"]].to_numpy())
    colmap_image = np.zeros(len(obs), dtype=np.int64)
    p2d_idx = np.zeros(len(obs), dtype=np.int64)
    order = np.argsort(obs_image, kind="stable")
    names, starts = np.unique(obs_image[order], return_index=True)
    rows_of_image = dict(zip(names.tolist(), np.split(order, starts[1:]), strict=True))
    img_station = images["station_id"].to_numpy(dtype=np.int64)
    img_name = images["image_id"].astype(str).to_numpy()
    img_camera = images["camera"].astype(str).to_numpy()
    frame_of_station: dict[int, int] = {}
    next_image = 1
    for frame_id, row in enumerate(reg.sort_values("station_id").to_dict("records"), start=1):
        station = int(row["station_id"])
        frame = pycolmap.Frame()
        frame.frame_id = frame_id
        frame.rig_id = RIG_ID
        frame.rig_from_world = rigid_to_colmap(pose_matrix(row))
        new_images = []
        for k in sorted(
            np.flatnonzero(img_station == station), key=lambda i: img_camera[i] != "main"
        ):
            idx = rows_of_image.get(str(img_name[k]))
            if idx is None or len(idx) == 0:
                continue
            image = pycolmap.Image(
                name=str(img_name[k]),
                keypoints=obs_uv[idx],
                camera_id=CAMERA_IDS[str(img_camera[k])],
                image_id=next_image,
            )
            image.frame_id = frame_id
            colmap_image[idx] = next_image
            p2d_idx[idx] = np.arange(len(idx))
            new_images.append(image)
            frame.add_data_id(image.data_id)
            next_image += 1
        if not new_images:
            continue
        rec.add_frame(frame)
        for image in new_images:
            rec.add_image(image)
        frame_of_station[station] = frame_id
    obs["colmap_image_id"] = colmap_image
    obs["point2d_idx"] = p2d_idx
    xyz_of = dict(
        zip(pts.index.tolist(), pts[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float), strict=True)
    )
    obs_target = obs["target_id"].to_numpy()
    order = np.argsort(obs_target, kind="stable")
    names, starts = np.unique(obs_target[order], return_index=True)
    point_of_target: dict[str, int] = {}
    for target, idx in zip(names.tolist(), np.split(order, starts[1:]), strict=True):
        track = pycolmap.Track()
        for i in idx:
            track.add_element(int(colmap_image[i]), int(p2d_idx[i]))
        point_of_target[str(target)] = int(rec.add_point3D(xyz_of[target], track))
    if not point_of_target:
        raise InputError(f"no target is observed in >= {min_rays} registered images")
    return ColmapModel(rec, frame_of_station, point_of_target, obs)


def read_points(model: ColmapModel) -> pd.DataFrame:
    """target_id str, x_mm, y_mm, z_mm float64 of every point in the model, by target_id."""
    rec = model.reconstruction
    rows = [
        (t, *np.asarray(rec.point3D(p).xyz, dtype=float))
        for t, p in sorted(model.point_of_target.items())
    ]
    return pd.DataFrame(rows, columns=["target_id", "x_mm", "y_mm", "z_mm"])


def _pose(rigid: pycolmap.Rigid3d | None, what: str) -> np.ndarray:
    if rigid is None:
        raise InputError(f"{what} has no pose")
    return rigid_from_colmap(rigid)


def read_poses(model: ColmapModel) -> pd.DataFrame:
    """POSE_COLUMNS (rig_from_world) of every frame in the model, by station_id."""
    rec = model.reconstruction
    rows = []
    for station, fid in sorted(model.frame_of_station.items()):
        rows.append(pose_row(station, _pose(rec.frame(fid).rig_from_world, f"station {station}")))
    return pd.DataFrame(rows, columns=list(POSE_COLUMNS))


def assistant_from_main(model: ColmapModel) -> np.ndarray:
    """4x4 ``assistant_from_main`` currently in the model's rig (changes only if refined)."""
    sensor = camera_sensor("assistant")
    return _pose(model.reconstruction.rig(RIG_ID).sensor_from_rig(sensor), "assistant camera")


def to_network(
    model: ColmapModel,
    rig: Rig,
    free_intrinsics: tuple[tuple[str, ...], tuple[str, ...]] = ((), ()),
    refine_sensor: bool = False,
    anisotropic: bool = False,
    image_terms: tuple[str, ...] = (),
) -> tuple[Network, list[str], list[int]]:
    """The model's current state as a `network.Network` (our pixel convention).

    ``image_terms``: per-image intrinsics (`network.IMAGE_TERMS`) as unknowns, from 0 (COLMAP
    holds one camera per sensor: the offsets live in the network only).

    ``anisotropic``: weight each observation by its full 2x2 centre covariance (the shape from
    `cov_uu_px2, cov_uv_px2, cov_vv_px2`, the scale from sigma_px) instead of sigma alone.

    Returns the network, the target label of each network point and the station of each
    network frame. Observations are ``model.obs`` rows in order. ``rig`` supplies the pixel
    pitch only (COLMAP does not store it); intrinsics and the rig offset come from the model.
    """
    rec = model.reconstruction
    stations = sorted(model.frame_of_station)
    frame_index = {model.frame_of_station[s]: i for i, s in enumerate(stations)}
    poses = [
        _pose(rec.frame(model.frame_of_station[s]).rig_from_world, f"station {s}") for s in stations
    ]
    targets = sorted(model.point_of_target)
    point_index = {t: i for i, t in enumerate(targets)}
    intr = []
    for cam in CAMERAS:
        c = camera_from_colmap(rec.camera(CAMERA_IDS[cam]), rig.intrinsics(cam).pixel_um)
        intr.append([c.fx_px, c.fy_px, c.cx_px, c.cy_px, *c.dist])
    obs = model.obs
    frame_of_image = {
        int(i): frame_index[int(rec.image(int(i)).frame_id)]
        for i in obs["colmap_image_id"].unique()
    }
    frame = np.array([frame_of_image[int(i)] for i in obs["colmap_image_id"]], dtype=np.int64)
    camera = (obs["camera"].to_numpy() == "assistant").astype(np.int64)
    offsets, free = image_intrinsics(frame, camera, len(stations), image_terms)
    net = Network(
        R=np.stack([p[:3, :3] for p in poses]),
        t=np.stack([p[:3, 3] for p in poses]),
        assistant_from_main=assistant_from_main(model),
        intrinsics=np.asarray(intr, dtype=float),
        X=np.stack(
            [np.asarray(rec.point3D(model.point_of_target[t]).xyz, dtype=float) for t in targets]
        ),
        frame=frame,
        camera=camera,
        point=np.array([point_index[t] for t in obs["target_id"]], dtype=np.int64),
        uv=obs[["u_px", "v_px"]].to_numpy(dtype=float),
        sigma=obs["sigma_px"].to_numpy(dtype=float),
        free_intrinsics=free_intrinsics,
        refine_sensor=refine_sensor,
        shape=_shapes(obs) if anisotropic else None,
        image_terms=tuple(image_terms),
        image_offsets=offsets if image_terms else None,
        image_free=free if image_terms else None,
    )
    return net, targets, stations


COVARIANCE_COLUMNS = ("cov_uu_px2", "cov_uv_px2", "cov_vv_px2")


def _shapes(obs: pd.DataFrame) -> np.ndarray:
    c = obs[list(COVARIANCE_COLUMNS)].to_numpy(dtype=float)
    cov = np.stack([np.stack([c[:, 0], c[:, 1]], 1), np.stack([c[:, 1], c[:, 2]], 1)], 1)
    return observation_shapes(cov, obs["sigma_px"].to_numpy(dtype=float))


def apply_network(
    model: ColmapModel, net: Network, targets: list[str], stations: list[int]
) -> None:
    """Write the network's poses, points, rig offset and intrinsics back into the model."""
    rec = model.reconstruction
    for i, s in enumerate(stations):
        rec.frame(model.frame_of_station[s]).rig_from_world = rigid_to_colmap(
            transform(net.R[i], net.t[i].tolist())
        )
    for i, t in enumerate(targets):
        rec.point3D(model.point_of_target[t]).xyz = net.X[i]
    crig = rec.rig(RIG_ID)
    crig.set_sensor_from_rig(camera_sensor("assistant"), rigid_to_colmap(net.assistant_from_main))
    for k, cam in enumerate(CAMERAS):
        camera = rec.camera(CAMERA_IDS[cam])
        params: np.ndarray = np.asarray(camera.params, dtype=float).copy()
        params[:4] = net.intrinsics[k, :4] + [
            0.0,
            0.0,
            COLMAP_PIXEL_OFFSET_PX,
            COLMAP_PIXEL_OFFSET_PX,
        ]
        params[4:8] = net.intrinsics[k, 4:8]
        if len(params) > 8:
            params[8] = net.intrinsics[k, 8]
        camera.params = params.tolist()
