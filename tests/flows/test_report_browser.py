"""The inspection report and the Prefect UI in a real headless browser (Debian's chromium).

A stored flatness run is produced through the CLI against the session's Prefect server; its
report is opened in chromium (through playwright, driving the system browser: no browser
download) and must load with no console error and no request other than the file itself; a
full-page screenshot must show a non-blank image where every figure is. Then the run's page in
the Prefect UI must show the markdown summary and the link artifact pointing at the report.
Screenshots go to `build/screenshots/` (or $IVMP_SCREENSHOT_DIR); their paths are printed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = Path(os.environ.get("IVMP_SCREENSHOT_DIR") or ROOT / "build" / "screenshots")
TOLERANCE_MM = 0.25

pytestmark = pytest.mark.server


def chromium_path() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        msg = "Debian's chromium is not installed (apt-get install -y chromium; .ci/run does it)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def bowed_panel(path: Path) -> Path:
    """A 3 m x 1.2 m panel bowed by 0.10 mm along x, with 6-10 um sigmas per axis."""
    rng = np.random.default_rng(11)
    grid_x, grid_y = np.meshgrid(np.linspace(0, 3000, 25), np.linspace(0, 1200, 9))
    x, y = grid_x.ravel(), grid_y.ravel()
    z = 0.10 * ((x - 1500) / 1500) ** 2 + rng.normal(0, 0.004, x.size)
    pd.DataFrame(
        {
            "id": [f"T{i}" for i in range(x.size)],
            "x": x,
            "y": y,
            "z": z,
            "sx_mm": 0.006 + 0.004 * x / 3000,
            "sy_mm": 0.006,
            "sz_mm": 0.008,
        }
    ).to_csv(path, index=False)
    return path


@pytest.fixture(scope="module")
def points_run(
    prefect_server: dict[str, str], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("report-run")
    env = {**prefect_server, "IVMP_STORE": str(tmp / "store")}
    out = subprocess.run(
        [
            sys.executable, "-m", "flows.cli", "flatness", str(bowed_panel(tmp / "panel.csv")),
            "--store", "--json", "--set", f"report.tolerance_mm={TOLERANCE_MM}",
        ],
        env=env, cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    run = json.loads((Path(summary["run_dir"]) / "run.json").read_text())
    return {"summary": summary, "run": run}


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            yield b
        finally:
            b.close()


def non_blank(image: Any, box: tuple[int, int, int, int]) -> float:
    """Fraction of pixels in `box` (left, top, right, bottom) that differ from the page white."""
    grey = np.asarray(image.crop(box).convert("L"), dtype=float)
    return float(np.mean(grey < 235.0)) if grey.size else 0.0


def check_report_page(browser: Any, report: Path, shot_name: str) -> tuple[Any, set[str]]:
    """Open `report` in chromium: no console error, no failed or outside request, every figure
    decoded and non-blank in a full-page screenshot. Returns the open page and the figure ids."""
    from PIL import Image

    page = browser.new_page(viewport={"width": 1280, "height": 900})
    console: list[str] = []
    requests: list[str] = []
    failed: list[str] = []

    def on_console(msg: Any) -> None:
        if msg.type in ("error", "warning"):
            console.append(f"{msg.type}: {msg.text}")

    page.on("console", on_console)
    page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
    page.on("request", lambda r: requests.append(r.url))
    page.on("requestfailed", lambda r: failed.append(r.url))
    page.goto(report.as_uri(), wait_until="load")
    assert console == [] and failed == [], (console, failed)
    # Self-contained: the only resource fetched is the page (figures are data URIs).
    assert [u for u in requests if not u.startswith("data:")] == [report.as_uri()]
    imgs = page.eval_on_selector_all(
        "figure img",
        "els => els.map(e => {const r = e.getBoundingClientRect();"
        " return {id: e.parentElement.id, ok: e.complete && e.naturalWidth > 0,"
        " box: [r.left, r.top + window.scrollY, r.right, r.bottom + window.scrollY]}})",
    )
    assert imgs and all(i["ok"] for i in imgs), imgs
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shot = SCREENSHOTS / shot_name
    page.screenshot(path=str(shot), full_page=True)
    print(f"\nreport screenshot: {shot}")
    image = Image.open(shot)
    for i in imgs:
        left, top, right, bottom = (int(round(v)) for v in i["box"])
        assert right - left > 200 and bottom - top > 150, i
        assert non_blank(image, (left, top, right, bottom)) > 0.03, i["id"]
    # The check can fail: the margin beside the page column is blank.
    assert non_blank(image, (1180, 0, 1280, 800)) < 0.01
    return page, {i["id"] for i in imgs}


def test_report_loads_self_contained_with_every_figure(
    points_run: dict[str, Any], browser: Any
) -> None:
    summary = points_run["summary"]
    page, ids = check_report_page(browser, Path(summary["report"]), "report-points-run.png")
    assert {"fig-deviation_map", "fig-deviation_histogram", "fig-sigma_along_panel",
            "fig-de_pso_convergence"} == ids, ids  # fmt: skip
    # Verdict first, with the run's own numbers: 0.10 mm bow + noise, U well inside 0.25 mm.
    verdict = page.inner_text("#verdict")
    assert verdict.startswith("PASS"), verdict
    # One estimate with its U and interval, consistent; the raw minimum zone labelled beside it.
    est, (lo, hi) = summary["flatness_estimate_mm"], summary["flatness_ci95_mm"]
    assert f"Flatness {est:.4f} mm" in verdict
    assert f"U = \u2212{est - lo:.4f} / +{hi - est:.4f} mm (95 %)" in verdict
    assert f"raw minimum zone {summary['flatness_mm']:.4f} mm" in verdict
    assert "ISO 14253-1" in verdict
    assert f"tolerance {TOLERANCE_MM:.4f} mm" in verdict
    # Sections without data say why (an imported run has no adjustment, nor truth).
    assert "no adjust stage in this run" in page.inner_text("#residuals + p")
    assert page.locator("#simulation").count() == 0
    page.close()


@pytest.mark.slow
def test_quick_demo_report_in_chromium(
    prefect_server: dict[str, str], tmp_path: Path, browser: Any
) -> None:
    """The full inspection pipeline's report: photogrammetry sections and the simulation check."""
    env = {**prefect_server, "IVMP_STORE": str(tmp_path / "store")}
    out = subprocess.run(
        [sys.executable, "-m", "flows.cli", "demo", "--quick", "--json"],
        env=env, cwd=ROOT, capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    page, ids = check_report_page(browser, Path(summary["report"]), "report-quick-demo.png")
    assert {"fig-residuals_per_image", "fig-residual_histogram", "fig-scale_bar_check",
            "fig-truth_errors", "fig-deviation_map"} <= ids, ids  # fmt: skip
    assert "no tolerance given" in page.inner_text("#verdict").lower()  # the demo sets none
    sim = page.inner_text("#simulation + .sim")
    assert "no processing stage read the truth" in sim
    assert page.locator("#qa + table td.ok, #qa + table td.bad").count() >= 3
    page.close()


def test_prefect_ui_shows_summary_and_report_link(points_run: dict[str, Any], browser: Any) -> None:
    link = points_run["run"]["prefect_flow_run"]
    assert link["id"] and link["url"].endswith(link["id"]), link
    assert points_run["summary"]["prefect_flow_run_url"] == link["url"]
    assert points_run["summary"]["verdict"] == "PASS"
    assert points_run["summary"]["decision_rule"] == "iso14253-1"
    report_uri = Path(points_run["summary"]["report"]).as_uri()
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(f"{link['url']}?tab=Artifacts")
    for key in ("ivmp-report", "ivmp-report-link", "ivmp-flatness"):
        page.get_by_text(key, exact=True).first.wait_for(timeout=60_000)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shot = SCREENSHOTS / "prefect-ui-flow-run-artifacts.png"
    page.screenshot(path=str(shot))
    print(f"\nPrefect UI screenshot: {shot}")
    # The summary artifact shows the verdict; the link artifact links the report file.
    page.get_by_text("ivmp-report", exact=True).first.click()
    heading = page.get_by_text("PASS: panel flatness", exact=True)
    try:
        heading.first.wait_for(timeout=60_000)
    finally:
        page.screenshot(path=str(SCREENSHOTS / "prefect-ui-summary.png"))
    assert f"{points_run['summary']['flatness_mm']:.4f} mm" in page.inner_text("body")
    page.go_back()
    page.get_by_text("ivmp-report-link", exact=True).first.click()
    page.get_by_text("inspection report (PASS)").first.wait_for(timeout=60_000)
    # The UI's markdown renderer drops a file:// href, so the path is in the description too;
    # the raw artifact holds the link itself.
    assert str(Path(points_run["summary"]["report"])) in page.inner_text("body")
    page.get_by_text("Raw", exact=True).first.click()
    page.get_by_text(report_uri).first.wait_for(timeout=60_000)
    shot = SCREENSHOTS / "prefect-ui-report-link.png"
    page.screenshot(path=str(shot))
    print(f"Prefect UI link screenshot: {shot}")
    page.close()


def test_prefect_ui_lands_on_the_runs_without_promotion(
    prefect_server: dict[str, str], browser: Any
) -> None:
    base = f"http://127.0.0.1:{prefect_server['IVMP_PREFECT_PORT']}"
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(f"{base}/v2/runs", wait_until="domcontentloaded", timeout=120_000)
    page.get_by_text("Runs", exact=True).first.wait_for(timeout=60_000)
    page.get_by_text("Settings", exact=True).first.wait_for(timeout=60_000)  # sidebar drawn
    # The sidebar shows the promotion until the UI has read the server's settings.
    promos = ("Ready to scale?", "Upgrade", "Join the community", "Join the Community")
    for _ in range(60):
        body = page.inner_text("body")
        if not any(p in body for p in promos):
            break
        page.wait_for_timeout(1000)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "prefect-ui-runs.png"))
    page.close()
    # PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT=false: no sign-up, upgrade or community prompt.
    for promo in promos:
        assert promo not in body, promo
