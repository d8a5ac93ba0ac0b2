"""Pairing stored photographs into rig stations by name (or by EXIF time), never by sort order.

A rig station is one exposure of both cameras. Which file belongs to which camera and station is
read from its name: a regular expression with the named groups `camera` and `frame`
(`(?P<camera>\\d{3})_(?P<frame>\\d{4})` for `043_0005_Scaled.tif`), or, without one, the legacy
globs (`*main*.png`, `*assistant*.png`) with the camera word removed from the name as the frame.
When names do not pair, the EXIF DateTime (to the second) is the frame. A frame seen by one
camera only is excluded with its reason (the rig adjustment models a station as one rig pose
seen by both cameras; a lone image of a planar field would need its own six pose unknowns from
one view and adds no triangulation), and the exclusion is recorded in the replay.

Refused in one line (InputError), before anything is started or stored: a pattern that is not a
regular expression or lacks the groups, a pattern matching no file, one or more than two
cameras, a camera/frame pair given twice, the same bytes at two places, a camera whose images
differ in size, nothing left to pair.
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from PIL import Image

from ivmp_core.errors import InputError
from tasks.sources.image_files import IMAGE_SUFFIXES
from tasks.sources.replay import ExcludedFile, ReplayFile, ReplaySource
from tasks.storage.store import sha256_file

EXIF_DATETIME = 306  # TIFF/EXIF tag DateTime
EXIF_IFD = 0x8769
EXIF_DATETIME_ORIGINAL = 36867


@dataclass(frozen=True)
class NamedImage:
    path: Path
    camera: str
    frame: str


def exif_time(path: Path) -> str | None:
    """DateTimeOriginal (else DateTime) of an image file as its EXIF string, or None."""
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            # DateTimeOriginal lives in the EXIF sub-IFD, or (these TIFFs) in the main IFD.
            value = (
                exif.get_ifd(EXIF_IFD).get(EXIF_DATETIME_ORIGINAL)
                or exif.get(EXIF_DATETIME_ORIGINAL)
                or exif.get(EXIF_DATETIME)
            )
    except (OSError, ValueError):
        return None
    return str(value).strip() if value else None


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) in px from the file header, or InputError naming the file."""
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (OSError, ValueError):
        raise InputError(
            f"{path}: not a readable image (truncated or unsupported format)"
        ) from None


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError(f"{folder}: replay folder not found")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _by_pattern(files: list[Path], pattern: str, folder: Path) -> list[NamedImage]:
    try:
        rx = re.compile(pattern)
    except re.error as exc:
        raise InputError(f"--pair {pattern!r} is not a regular expression: {exc}") from None
    if not {"camera", "frame"} <= set(rx.groupindex):
        raise InputError(
            f"--pair {pattern!r} needs the named groups (?P<camera>...) and (?P<frame>...)"
        )
    named = []
    for p in files:
        m = rx.search(p.name)
        if m:
            named.append(NamedImage(p, m.group("camera"), m.group("frame")))
    if not named:
        raise InputError(f"{folder}: --pair {pattern!r} matches none of its {len(files)} images")
    return named


def _by_globs(folder: Path, main_glob: str, assistant_glob: str) -> list[NamedImage]:
    named = []
    for camera, glob in (("main", main_glob), ("assistant", assistant_glob)):
        word = glob.strip("*").split("*")[0].split(".")[0]
        for p in sorted(folder.glob(glob)):
            frame = p.name.replace(word, "", 1) if word else p.name
            named.append(NamedImage(p, camera, frame))
    if not any(n.camera == "main" for n in named):
        raise InputError(f"{folder}: no main-camera images match {main_glob!r}")
    return named


def exif_seconds(text: str) -> float:
    """Seconds (any epoch, consistent within a campaign) from an EXIF time string:
    `2023:10:02 10:31:05` or the day-first/month-first `10/2/2023 10:31:5.000000`."""
    nums = [float(x) for x in re.findall(r"\d+(?:\.\d+)?", text)]
    if len(nums) < 6:
        raise ValueError(text)
    a, b, c, hh, mm, ss = nums[:6]
    year, month, day = (a, b, c) if a > 31 else (c, a, b)
    stamp = datetime(int(year), int(month), int(day), tzinfo=UTC).timestamp()
    return stamp + hh * 3600.0 + mm * 60.0 + ss


def _frames_by_time(named: list[NamedImage], tolerance_s: float = 1.0) -> list[NamedImage]:
    """Frames from EXIF time: the two cameras' clocks may differ by a constant offset (here
    about 4 min), so the offset that pairs the most shots within `tolerance_s` is found first;
    each frame is then labelled by its first camera's time string."""
    times: dict[Path, float] = {}
    text: dict[Path, str] = {}
    for n in named:
        t = exif_time(n.path)
        try:
            times[n.path] = exif_seconds(t or "")
        except ValueError:
            raise InputError(
                f"{n.path}: names do not pair and the image has no usable EXIF time; "
                "give --pair REGEX"
            ) from None
        text[n.path] = str(t)
    cams = sorted({n.camera for n in named})
    a = [n for n in named if n.camera == cams[0]]
    b = [n for n in named if n.camera == cams[1]]
    ta = np.array([times[n.path] for n in a])
    tb = np.array([times[n.path] for n in b])
    diffs = (tb[None, :] - ta[:, None]).ravel()
    counts = [(int((np.abs(diffs - d) <= tolerance_s).sum()), -abs(d), d) for d in diffs]
    offset = max(counts)[2]
    out = [NamedImage(n.path, n.camera, text[n.path]) for n in a]
    for n, t in zip(b, tb, strict=True):
        near = np.flatnonzero(np.abs(ta + offset - t) <= tolerance_s)
        label = text[a[near[0]].path] if len(near) == 1 else f"unpaired {text[n.path]}"
        out.append(NamedImage(n.path, n.camera, label))
    return out


def _frames_pair(named: list[NamedImage]) -> bool:
    frames: dict[str, set[str]] = defaultdict(set)
    for n in named:
        frames[n.frame].add(n.camera)
    return any(len(c) == 2 for c in frames.values())


def _frame_key(frame: str) -> tuple[int, str]:
    return (int(frame), frame) if frame.isdigit() else (0, frame)


def pair_images(
    folder: Path | str,
    pattern: str | None = None,
    *,
    main_camera: str | None = None,
    main_glob: str = "*main*.png",
    assistant_glob: str = "*assistant*.png",
) -> ReplaySource:
    """The stored images of `folder` as a replay of rig stations (see the module docstring).

    `main_camera`: the `camera` group value of the main (reference) camera; default the first
    camera label in sorted order. Station ids count the paired frames in frame order (numeric
    when every frame label is digits).
    """
    folder = Path(folder)
    files = _images(folder)
    if pattern is not None:
        named = _by_pattern(files, pattern, folder)
    else:
        named = _by_globs(folder, main_glob, assistant_glob)
    cameras = sorted({n.camera for n in named})
    if len(cameras) > 2:
        raise InputError(
            f"{folder}: images from {len(cameras)} cameras ({', '.join(cameras[:6])}); "
            "a rig station has two"
        )
    if len(cameras) < 2:
        raise InputError(f"{folder}: images from one camera only ({cameras[0]}); a rig has two")
    if pattern is None and not _frames_pair(named):
        named = _frames_by_time(named)
    if pattern is not None:
        main = main_camera if main_camera is not None else cameras[0]
        if main not in cameras:
            raise InputError(
                f"main camera {main!r} is none of the cameras found ({', '.join(cameras)})"
            )
        role = {main: "main", next(c for c in cameras if c != main): "assistant"}
    else:
        role = {"main": "main", "assistant": "assistant"}
    seen: dict[tuple[str, str], Path] = {}
    for n in named:
        key = (n.camera, n.frame)
        if key in seen:
            raise InputError(
                f"{folder}: camera {n.camera} frame {n.frame} given twice "
                f"({seen[key].name}, {n.path.name})"
            )
        seen[key] = n.path
    sizes: dict[str, tuple[tuple[int, int], Path]] = {}
    hashes: dict[str, NamedImage] = {}
    digest = {}
    for n in named:
        size = image_size(n.path)
        first = sizes.setdefault(n.camera, (size, n.path))
        if first[0] != size:
            raise InputError(
                f"{folder}: camera {n.camera} images differ in size: {first[1].name} is "
                f"{first[0][0]}x{first[0][1]} px, {n.path.name} {size[0]}x{size[1]} px"
            )
        h = sha256_file(n.path)
        if h in hashes:
            first_shot = hashes[h]
            raise InputError(
                f"{folder}: {first_shot.path.name} (camera {first_shot.camera} frame "
                f"{first_shot.frame}) and {n.path.name} (camera {n.camera} frame {n.frame}) are "
                "the same image: a duplicated image would count as an independent view"
            )
        hashes[h] = n
        digest[n.path] = h
    frames: dict[str, dict[str, NamedImage]] = defaultdict(dict)
    for n in named:
        frames[n.frame][n.camera] = n
    files_out, excluded = [], []
    station = 0
    for frame in sorted(frames, key=_frame_key):
        shots = frames[frame]
        if len(shots) < 2:
            (only,) = shots.values()
            excluded.append(
                ExcludedFile(
                    path=str(only.path.resolve()),
                    reason=f"frame {frame}: camera {only.camera} only (a station needs both cameras)",
                )
            )
            continue
        for cam_label, n in sorted(shots.items(), key=lambda kv: role[kv[0]] != "main"):
            files_out.append(
                ReplayFile(
                    path=str(n.path.resolve()),
                    sha256=digest[n.path],
                    camera=role[cam_label],  # type: ignore[arg-type]
                    station_id=station,
                    frame=frame,
                )
            )
        station += 1
    if not files_out:
        raise InputError(f"{folder}: no frame was taken by both cameras")
    return ReplaySource(files=tuple(files_out), excluded=tuple(excluded))
