"""Per-image thumbnails of the report (tasks.reporting.thumbnails)."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

from tasks.reporting.thumbnails import draw_thumbnail, thumbnails_block


def test_thumbnail_draws_coded_uncoded_and_rejected_where_they_are() -> None:
    image = np.full((400, 800), 40, dtype=np.uint8)
    obs = pd.DataFrame(
        {"u_px": [100.0, 600.0], "v_px": [100.0, 300.0], "code_id": pd.array([55, pd.NA], "Int64")}
    )
    rejected = pd.DataFrame({"u_px": [400.0], "v_px": [200.0]})
    png = draw_thumbnail(image, obs, rejected, width_px=400)
    thumb = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert thumb.shape[:2] == (200, 400)
    b, g, r = (thumb[..., i].astype(int) for i in range(3))
    green = (g - r > 35) & (g - b > 30)
    blue = (b - r > 50) & (b - g > 25)
    red = (r - g > 100) & (r > b + 60)
    ys, xs = np.nonzero(green)
    assert abs(np.median(xs) - 50) < 20 and abs(np.median(ys) - 50) < 20  # coded at (100, 100)/2
    ys, xs = np.nonzero(blue)
    assert abs(np.median(xs) - 300) < 6 and abs(np.median(ys) - 150) < 6
    ys, xs = np.nonzero(red)
    assert abs(np.median(xs) - 200) < 4 and abs(np.median(ys) - 100) < 4
    page = thumbnails_block([("s000_main", png, "s000_main: 1 coded, 1 uncoded, 1 rejected")])
    assert 'id="images"' in page and "1 rejected" in page and page.count("data:image/jpeg") == 1
    assert thumbnails_block([]) == ""
