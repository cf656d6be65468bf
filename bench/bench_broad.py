"""Orientation filters on the BROAD trials (../shared/data/imu/broad) against the authors' published
Madgwick results.

Prints JSON: per trial and filter the total / heading / inclination RMSE (degrees, BROAD's metric
over the `movement` samples) and the published Madgwick RMSE at the same β, plus the reproduction
error of our Madgwick at three gains of the authors' grid.

    .venv/bin/python bench/bench_broad.py [--beta 0.12]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from fusion.filters import estimate_orientations, orientation_rmse_deg
from gtcapture.frames import wxyz_to_xyzw

BROAD_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "imu" / "broad"
METRICS = ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")
# Gains checked against the published grid: the authors' best common gain and two others.
# (At β ≤ 0.05 the filter forgets its start slowly, and BROAD's `quatFromAccMag`, which is the
# acc/mag orientation only for a sensor starting near the ENU axes (measured: 60° off for a
# sensor yawed 30°), starts a few degrees from ours on these trials: up to 0.05° of RMSE.)
CHECK_BETAS = (0.12, 0.2, 0.3)


def broad_trials(broad_dir: Path = BROAD_DIR) -> list[Path]:
    return sorted((broad_dir / "hdf5").glob("*.hdf5"))


def load_trial(path: Path) -> dict:
    """One BROAD trial: acc (N,3) m/s², gyr rad/s, mag µT, q_ref (N,4) x,y,z,w ENU (NaN while
    occluded; the file stores w,x,y,z), movement (N,) bool, rate_hz."""
    import h5py

    with h5py.File(path, "r") as f:
        return dict(
            name=path.stem,
            acc=f["imu_acc"][:], gyr=f["imu_gyr"][:], mag=f["imu_mag"][:],
            q_ref=wxyz_to_xyzw(f["opt_quat"][:]), movement=f["movement"][:].astype(bool),
            rate_hz=float(f.attrs["sampling_rate"]),
        )


def published_madgwick(broad_dir: Path = BROAD_DIR) -> tuple[np.ndarray, dict]:
    """(betas (G,), {trial name: {metric: (G,) RMSE deg}}) from results_madgwick.mat: structs
    `<metric>` with one field `trial_<name>` per trial holding the RMSE over the β grid."""
    from scipy.io import loadmat

    m = loadmat(broad_dir / "published_results" / "results_madgwick.mat", squeeze_me=True)
    betas = np.atleast_1d(m["param_values"]["beta"].item()).astype(float)
    names = [n[len("trial_"):] for n in m["total_rmse_deg"].dtype.names]
    return betas, {n: {k: np.atleast_1d(m[k][f"trial_{n}"].item()) for k in METRICS} for n in names}


def run_filter(trial: dict, filter: str, beta: float, reference_field: str = "paper") -> dict[str, float]:
    q = estimate_orientations(trial["acc"][:, None], trial["gyr"][:, None], trial["mag"][:, None],
                              trial["rate_hz"], filter=filter, beta=beta, reference_field=reference_field)[:, 0]
    return orientation_rmse_deg(q, trial["q_ref"], trial["movement"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--beta", type=float, default=0.12)
    args = parser.parse_args()
    betas, published = published_madgwick()
    table, reproduction = {}, {}
    for path in broad_trials():
        trial = load_trial(path)
        row = {}
        for label, filter, field in (("madgwick", "madgwick", "paper"),
                                     ("madgwick_ahrs_c", "madgwick", "madgwick_ahrs_c"),
                                     ("vqf", "vqf", "paper"), ("fusion", "fusion", "paper")):
            t0 = time.perf_counter()
            row[label] = run_filter(trial, filter, args.beta, field)
            row[label]["seconds"] = round(time.perf_counter() - t0, 4)
        g = int(np.argmin(np.abs(betas - args.beta)))
        row["published_madgwick"] = {k: float(published[trial["name"]][k][g]) for k in METRICS}
        table[trial["name"]] = row
        reproduction[trial["name"]] = {}
        for beta in CHECK_BETAS:
            g = int(np.argmin(np.abs(betas - beta)))
            ours = run_filter(trial, "madgwick", beta, "madgwick_ahrs_c")
            paper = run_filter(trial, "madgwick", beta, "paper")
            reproduction[trial["name"]][f"beta={beta}"] = {
                "max_abs_diff_deg_madgwick_ahrs_c": max(abs(ours[k] - published[trial["name"]][k][g]) for k in METRICS),
                "max_abs_diff_deg_paper_field": max(abs(paper[k] - published[trial["name"]][k][g]) for k in METRICS),
            }
    print(json.dumps({"beta": args.beta, "rmse_deg": table, "reproduction_of_published": reproduction}, indent=1))


if __name__ == "__main__":
    main()
