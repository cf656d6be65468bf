"""Size of a trial's recording (trial.rrd) per second of trial, against the budget.

The budget (issue 12): ≤ 200 MB for a 75 s trial, i.e. 2.67 MB per trial second, with clouds
dense enough to judge the fit.  Writes the trial's recording as `gtcapture evaluate` does and
prints JSON: bytes per trial second, the projection to 75 s, a breakdown by part (read back with
rerun's reader: clouds, depth images, skeletons, IMU axes, body, series, documents), and as the
reference measured in the same run the trial's own depth recording (kinect/*.png) per second.

    python bench/bench_rrd_size.py [TRIAL]

Without TRIAL it simulates a 6 s session and runs the pipeline on it (a few minutes; setup
output goes to stderr, the JSON alone to stdout).
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import rerun as rr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval import trial_recording  # noqa: E402
from gtcapture import layout  # noqa: E402
from gtcapture.cli import main as gtcapture_main  # noqa: E402

BUDGET_MB_PER_75_S = 200.0


def simulate_trial(root: Path) -> Path:
    out = root / "session"
    with contextlib.redirect_stdout(sys.stderr):
        for argv in (["simulate", str(out), "--motion", "upper-arms", "--seconds", "6", "--trials", "1", "--quiet"],
                     ["calibrate", str(out)]):
            if gtcapture_main(argv):
                raise SystemExit(f"bench: `gtcapture {' '.join(argv)}` failed")
        session = layout.Session.open(out)
        trial = session.trial(session.trial_ids()[0]).path
        for argv in (["ingest", str(trial)], ["fuse", str(trial)], ["fit", str(trial), "--quiet"]):
            if gtcapture_main(argv):
                raise SystemExit(f"bench: `gtcapture {' '.join(argv)}` failed")
    return trial


def part_of(entity: str) -> str:
    if entity.endswith("/points"):
        return "clouds"
    if entity.endswith("/image"):
        return "depth_images"
    if entity.startswith("/world/imus"):
        return "imu_axes"
    if entity.startswith("/world/body"):
        return "body"
    if entity.startswith(("/world/ground_truth", "/world/garment", "/world/truth")):
        return "skeletons"
    if entity.startswith("/docs"):
        return "documents"
    if entity.startswith(("/errors", "/fit", "/displacement", "/ir")):
        return "series"
    return "other"


def breakdown(path: Path) -> dict[str, float]:
    """Uncompressed bytes per part (arrow buffers of every chunk), MB."""
    sizes = Counter()
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        sizes[part_of(chunk.entity_path)] += chunk.to_record_batch().nbytes
    return {k: round(v / 1e6, 2) for k, v in sizes.most_common()}


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        trial_dir = Path(sys.argv[1]) if len(sys.argv) > 1 else simulate_trial(Path(tmp))
        trial = layout.Trial.open(trial_dir)
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(sys.stderr):
            if gtcapture_main(["evaluate", str(trial_dir)]):
                raise SystemExit("bench: `gtcapture evaluate` failed")
        write_s = time.perf_counter() - t0
        rrd_bytes = trial.rrd_path.stat().st_size
        frames = trial.kinect(trial.session.camera_names[0]).frames()
        duration_s = float(frames.t_host_s[-1] - frames.t_host_s[0])
        depth_bytes = sum(p.stat().st_size for p in (trial.path / "kinect").rglob("*.png"))
        per_s = rrd_bytes / duration_s
        report = {
            "trial": str(trial_dir), "trial_s": round(duration_s, 2),
            "rrd_bytes_per_trial_s": round(per_s),
            "rrd_mb_for_75_s": round(per_s * 75.0 / 1e6, 1), "budget_mb_for_75_s": BUDGET_MB_PER_75_S,
            "fraction_of_budget": round(per_s * 75.0 / 1e6 / BUDGET_MB_PER_75_S, 3),
            "reference_depth_png_bytes_per_trial_s": round(depth_bytes / duration_s),
            "rrd_over_depth_recording": round(rrd_bytes / depth_bytes, 3),
            "evaluate_s_per_trial_s": round(write_s / duration_s, 2),
            "settings": {"skeleton_rate_hz": trial_recording.RECORDING_RATE_HZ,
                         "cloud_rate_hz": trial_recording.CLOUD_RATE_HZ,
                         "cloud_stride_px_person": trial_recording.CLOUD_STRIDE_PX,
                         "cloud_stride_px_background": trial_recording.BACKGROUND_STRIDE_PX,
                         "person_margin_m": trial_recording.PERSON_MARGIN_M,
                         "depth_image_stride_px": trial_recording.IMAGE_STRIDE_PX,
                         "depth_image_rate_hz": trial_recording.CLOUD_RATE_HZ},
            "uncompressed_mb_by_part": breakdown(trial.rrd_path),
        }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
