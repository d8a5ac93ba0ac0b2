"""Report block: one thumbnail per image with what extraction found drawn on it, and the
image's residuals from the adjustment.

Green circles with their number: coded targets (the code family's target number); blue:
uncoded; red crosses: observations the adjustment rejected. Each caption gives the image's RMS
residual (px, per axis) and its counts. The pictures are drawn with OpenCV on a downscaled
copy of the stored image (the acquire stage's file, as extraction read it).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from tasks.sources.image_files import read_image, to_grey
from tasks.storage.schemas import IMAGES, OBSERVATIONS
from tasks.storage.store import StageRef, Store

THUMB_WIDTH_PX = 480


def _to_8bit(image: np.ndarray) -> np.ndarray:
    grey = to_grey(image) if image.ndim == 3 else image
    if grey.dtype != np.uint8:
        grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def draw_thumbnail(
    image: np.ndarray, obs: pd.DataFrame, rejected: pd.DataFrame, width_px: int = THUMB_WIDTH_PX
) -> bytes:
    """JPEG of `image` scaled to `width_px` with the observations (u_px, v_px, code_id) and the
    rejected ones (u_px, v_px) drawn on it."""
    canvas = _to_8bit(image)
    k = width_px / canvas.shape[1]
    size = (width_px, max(1, round(canvas.shape[0] * k)))
    canvas = cv2.resize(canvas, size, interpolation=cv2.INTER_AREA)
    codes = obs["code_id"].astype("Int64").tolist()
    for u, v, code in zip(obs["u_px"], obs["v_px"], codes, strict=True):
        p = (round(float(u) * k), round(float(v) * k))
        coded = code is not pd.NA and code is not None
        cv2.circle(canvas, p, 5 if coded else 3, (40, 170, 40) if coded else (200, 120, 30), 1)
        if coded:
            cv2.putText(
                canvas, str(code), (p[0] + 5, p[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                (20, 140, 20), 1, cv2.LINE_AA,
            )  # fmt: skip
    for u, v in zip(rejected["u_px"], rejected["v_px"], strict=True):
        p = (round(float(u) * k), round(float(v) * k))
        cv2.drawMarker(canvas, p, (30, 30, 220), cv2.MARKER_TILTED_CROSS, 9, 2)
    # JPEG: 38 thumbnails are ~1 MB of page instead of ~6 MB as PNG.
    ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:  # pragma: no cover - OpenCV encodes any 8-bit BGR array
        raise OSError("could not encode a thumbnail")
    return buf.tobytes()


def thumbnails(
    store: Store,
    acquire: StageRef,
    extract: StageRef,
    residuals: pd.DataFrame | None,
    rejected: pd.DataFrame | None,
) -> list[tuple[str, bytes, str]]:
    """(image_id, JPEG, caption) per stored image, in station order."""
    images = store.read_table(acquire, IMAGES).sort_values(["station_id", "camera"])
    obs = store.read_table(extract, OBSERVATIONS)
    rej = rejected if rejected is not None else pd.DataFrame(columns=["image_id", "u_px", "v_px"])
    out = []
    for img in images.itertuples():
        mine = obs[obs["image_id"] == img.image_id]
        bad = rej[rej["image_id"] == img.image_id]
        picture = read_image(Path(acquire.dir) / str(img.path))
        caption = f"{img.image_id}: {int(mine['code_id'].notna().sum())} coded, "
        caption += f"{int(mine['code_id'].isna().sum())} uncoded, {len(bad)} rejected"
        if residuals is not None:
            res = residuals[(residuals["image_id"] == img.image_id) & residuals["used"]]
            if len(res):
                rms = np.sqrt(np.mean(np.r_[res["du_px"] ** 2, res["dv_px"] ** 2]))
                caption += f"; residual RMS {rms:.3f} px ({len(res)} used)"
        out.append((str(img.image_id), draw_thumbnail(picture, mine, bad), caption))
    return out


def thumbnails_block(items: list[tuple[str, bytes, str]]) -> str:
    """The HTML section (empty when the run has no stored images, e.g. imported points)."""
    if not items:
        return ""
    figs = "".join(
        f'<figure id="thumb-{html.escape(i)}"><img alt="{html.escape(c)}" style="width:480px" '
        f'src="data:image/jpeg;base64,{base64.b64encode(png).decode()}">'
        f"<figcaption>{html.escape(c)}</figcaption></figure>"
        for i, png, c in items
    )
    return (
        '<h2 id="images">Images</h2><p>What extraction found in every image: green circles with '
        "their number are coded targets, blue circles uncoded ones, red crosses observations "
        f'the adjustment rejected.</p><div class="row" style="flex-wrap:wrap">{figs}</div>'
    )
