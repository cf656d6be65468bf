"""Check a trial's recording in rerun's web viewer in a real browser (headless Chromium).

Serves the trial with `gtcapture view --web`'s code, loads the page in Debian's Chromium through
selenium and chromedriver (WebGL through SwiftShader: --use-angle=swiftshader --use-gl=angle
--enable-unsafe-swiftshader), waits until the data has streamed (the 3D view's pixel counts stop
changing), saves a screenshot of the default layout and checks from its pixels that the 3D view
draws both clouds (each camera's colour), the ground-truth skeleton and the garment skeleton,
and that no view shows a warning or error badge (the viewer's badge colours outside its top bar,
where "Software rasterizer" is expected here).  Prints JSON; exits 1 if a check fails.  Without a
browser (chromium, chromedriver, selenium) it prints the reason and exits 0 (skipped).

    python bench/check_viewer_browser.py [TRIAL] [--out docs/figures/viewer-trial.png]

Without TRIAL it simulates an 8 s upper-arms session and runs the pipeline on it (minutes).
`make viewer-check` installs Chromium when it is missing and runs this.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.rerun_log import CAMERA_COLORS, GT_COLOR, error_colors
from gtcapture import layout
from gtcapture.cli.view import recordings, serve_web

CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                  "--use-gl=angle", "--enable-unsafe-swiftshader", "--window-size=1600,1000")
# The viewer's badge colours (light theme), measured on its badges in this browser: a view that
# cannot show some of its content carries the error badge (as the 3D view did with points under
# a pinhole); warnings are orange.
BADGE_RGB = {"warning": (255, 122, 12), "error": (236, 0, 79)}
BADGE_MIN_PIXELS = 3
TOP_BAR_PX = 36
# The 3D view in the stored layout: the left 3/5 of the window, above the legend.
VIEW3D_FRACTION = (0.0, 0.09, 0.58, 0.64)  # x0, y0, x1, y1
# Well below the counts in docs/figures/viewer-trial.png (cam0 1504, cam1 1397, ground truth 180,
# garment 392) and well above those of a view that lacks them (≤ 10 measured).
MIN_PIXELS = {"cam0": 300, "cam1": 300, "ground_truth": 60, "garment": 100}


def browser() -> tuple[str, str] | str:
    """(chromium, chromedriver) paths, or the reason the check cannot run."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install selenium)"
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if chromium is None or driver is None:
        return "no browser: install Debian's chromium and chromium-driver (make viewer-check does)"
    return chromium, driver


def colour_counts(image_rgb: np.ndarray, colours: dict[str, list[tuple[int, int, int]]]) -> dict[str, int]:
    """Pixels (H, W, 3) uint8 of each named colour family, blended with the background or not.

    A drawn point or line pixel is α·C + (1 − α)·bg (anti-aliasing, small points), so its offset
    from the background points along C − bg whatever α: a pixel counts for the family whose
    direction it matches (cosine ≥ 0.985) when it is at least 40 levels from the background.
    bg is the region's most common colour."""
    px = image_rgb.reshape(-1, 3).astype(np.float64)
    values, counts = np.unique(image_rgb.reshape(-1, 3), axis=0, return_counts=True)
    bg = values[np.argmax(counts)].astype(np.float64)
    d = px - bg
    norm = np.linalg.norm(d, axis=1)
    strong = norm >= 40.0
    unit = d[strong] / norm[strong, None]
    best_name = np.full(len(unit), "", dtype=object)
    best_cos = np.full(len(unit), 0.985)
    for name, family in colours.items():
        for c in family:
            v = np.asarray(c, dtype=np.float64) - bg
            cos = unit @ (v / np.linalg.norm(v))
            better = cos > best_cos
            best_cos[better], best_name[better] = cos[better], name
    return {name: int(np.sum(best_name == name)) for name in colours}


def badge_pixels(image_rgb: np.ndarray) -> dict[str, int]:
    """Pixels in each badge colour below the viewer's top bar (its "Software rasterizer" note is
    an expected warning here)."""
    below = image_rgb[TOP_BAR_PX:].astype(np.int64)
    return {name: int(np.sum(np.all(np.abs(below - np.array(rgb)) <= 12, axis=-1))) for name, rgb in BADGE_RGB.items()}


def line_pixel_counts(image_rgb: np.ndarray, colours: dict[str, np.ndarray], tol: int = 14) -> dict[str, int]:
    """Pixels within `tol` levels (every channel) of one of a family's colours (K, 3): the
    skeletons' bones are thick, flat-shaded lines, so their inner pixels are the colours logged."""
    px = image_rgb.reshape(-1, 1, 3).astype(np.int64)
    return {name: int(np.sum(np.any(np.all(np.abs(px - np.asarray(c, np.int64)[None]) <= tol, axis=-1), axis=1)))
            for name, c in colours.items()}


def analyse(png: bytes) -> dict:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    H, W, _ = image.shape
    x0, y0, x1, y1 = VIEW3D_FRACTION
    view = image[int(y0 * H):int(y1 * H), int(x0 * W):int(x1 * W)]
    counts = colour_counts(view, {"cam0": [CAMERA_COLORS[0]], "cam1": [CAMERA_COLORS[1]]})
    counts.update(line_pixel_counts(view, {"ground_truth": np.array([GT_COLOR]),
                                           "garment": error_colors(np.linspace(0.0, 45.0, 91))}))
    return {"view3d_pixels": counts, "badge_pixels": badge_pixels(image)}


def simulate_trial(root: Path) -> Path:
    from gtcapture.cli import main

    out = root / "session"
    steps = [["simulate", str(out), "--motion", "upper-arms", "--seconds", "8", "--trials", "1", "--quiet"],
             ["calibrate", str(out)]]
    for argv in steps:
        if main(argv):
            raise SystemExit(f"check: `gtcapture {' '.join(argv)}` failed")
    trial = layout.Session.open(out).trial(layout.Session.open(out).trial_ids()[0]).path
    for argv in (["ingest", str(trial)], ["fuse", str(trial)], ["fit", str(trial), "--quiet"],
                 ["evaluate", str(trial)]):
        if main(argv):
            raise SystemExit(f"check: `gtcapture {' '.join(argv)}` failed")
    return trial


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def check(trial: Path, out_png: Path, *, timeout_s: float = 300.0, poll_s: float = 8.0) -> dict:
    from selenium import webdriver
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.chrome.service import Service

    chromium, driver_path = browser()
    files, _ = recordings(trial)
    web_port = free_port()
    server, url = serve_web(files, web_port=web_port, grpc_port=free_port())
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    started = time.perf_counter()
    try:
        driver.get(url)
        previous, result, png = None, None, b""
        while time.perf_counter() - started < timeout_s:
            time.sleep(poll_s)
            try:
                png = driver.get_screenshot_as_png()
            except TimeoutException:  # the software renderer is busy with the stream: ask again later
                continue
            result = analyse(png)
            counts = result["view3d_pixels"]
            drawn = all(counts[k] >= MIN_PIXELS[k] for k in MIN_PIXELS)
            if drawn and previous is not None and all(
                    abs(counts[k] - previous[k]) <= 0.1 * max(previous[k], 1) for k in counts):
                break  # everything is drawn and the picture has stopped changing: the data has streamed
            previous = counts
        out_png.parent.mkdir(parents=True, exist_ok=True)
        out_png.write_bytes(png)
    finally:
        driver.quit()
        server.terminate()
        server.wait(timeout=10)
    if result is None:
        raise SystemExit(f"check: no screenshot of {url} within {timeout_s:.0f} s")
    counts = result["view3d_pixels"]
    checks = {f"{k}_drawn": counts[k] >= MIN_PIXELS[k] for k in MIN_PIXELS}
    checks["no_warning_or_error_badge"] = all(n < BADGE_MIN_PIXELS for n in result["badge_pixels"].values())
    return {"trial": str(trial), "recording_mb": round(sum(f.stat().st_size for f in files) / 1e6, 1),
            "seconds_to_streamed": round(time.perf_counter() - started, 1), "screenshot": str(out_png),
            **result, "min_pixels": MIN_PIXELS, "checks": checks, "passed": all(checks.values())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trial", nargs="?", type=Path, help="an evaluated trial (default: simulate one)")
    parser.add_argument("--out", type=Path, default=Path("viewer-trial.png"), help="where the screenshot goes")
    args = parser.parse_args()
    found = browser()
    if isinstance(found, str):
        print(json.dumps({"skipped": found}))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        trial = args.trial or simulate_trial(Path(tmp))
        report = check(trial, args.out)
    print(json.dumps(report, indent=2))
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
