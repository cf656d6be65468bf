"""Realism of the virtual Kinect's depth noise against real Kinect-v1 planes.

For every planar patch (floors and walls) of the real frames in ../shared/data/depth: fit the
plane (open3d RANSAC on the cropped patch, least squares on the inliers) and measure the
depth residual's σ; render the same plane with a virtual Kinect v1 of the same intrinsics and
measure it the same way; and evaluate the model's σ_z (Nguyen et al. 2012) at the inliers'
depths and angles.  The reference in the same run is the model: real/model and sim/model.
Also the simulated-plane check for both sensors over a grid of depths and angles.

    .venv/bin/python bench/bench_depth_noise.py
Prints one JSON object; exits 1 if the shared data is missing.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from gtcapture.depth_formats import read_depth
from gtcapture.sim.kinect import plane_realism, simulated_plane_noise

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "depth"
PCL = "pcl/grabber_sequences/tiff/frame_20121214T1422{}_depth.tiff"
# (file, (v0, v1, u0, u1), what the patch is)
PATCHES = [
    ("real_kinect_v1/TUM_depth.png", (420, 475, 180, 330), "TUM office floor between the chairs"),
    ("real_kinect_v1/TUM_depth.png", (300, 470, 200, 320), "TUM office floor, taller patch"),
    ("real_kinect_v1/TUM_depth.png", (30, 120, 350, 550), "TUM office back wall"),
    ("real_kinect_v1/NYU_depth.pgm", (400, 480, 150, 450), "NYU floor"),
    ("real_kinect_v1/NYU_depth.pgm", (380, 470, 300, 450), "NYU floor, right"),
    *[(PCL.format(stamp), rect, f"PCL grabber floor {side}, frame {stamp}")
      for stamp in ("55.814212", "56.068683", "56.332395")
      for rect, side in (((300, 470, 20, 200), "left"), ((350, 470, 400, 620), "right"))],
]


def simulated_grid() -> list[dict]:
    out = []
    for model in ("v1", "v2"):
        for z_m in (1.0, 2.0, 3.0, 4.0):
            for tilt_deg in (0.0, 30.0, 60.0):
                r = simulated_plane_noise(model, z_m, np.deg2rad(tilt_deg), np.random.default_rng(1))
                out.append({"model": model, "z_m": z_m, "tilt_deg": tilt_deg,
                            "sim_sigma_mm": round(1e3 * r["sim_sigma_m"], 3),
                            "model_sigma_mm": round(1e3 * r["model_sigma_m"], 3),
                            "sim_over_model": round(r["sim_sigma_m"] / r["model_sigma_m"], 3)})
    return out


def main() -> int:
    if not DATA.is_dir():
        print(json.dumps({"error": f"shared depth data not found at {DATA}"}))
        return 1
    rows = []
    for rel, rect, what in PATCHES:
        img = read_depth(DATA / rel)
        r = plane_realism(img.depth_mm, img.intrinsics, rect, model="v1", rng=np.random.default_rng(0))
        rows.append({"patch": what, "file": rel, "rect_v0_v1_u0_u1": list(rect),
                     "z_median_m": round(r["z_median_m"], 3), "theta_median_deg": round(r["theta_median_deg"], 1),
                     "inlier_fraction": round(r["inlier_fraction"], 3),
                     "real_sigma_mm": round(1e3 * r["real_sigma_m"], 2), "sim_sigma_mm": round(1e3 * r["sim_sigma_m"], 2),
                     "model_sigma_mm": round(1e3 * r["model_sigma_m"], 2),
                     "real_over_sim": round(r["real_sigma_m"] / r["sim_sigma_m"], 3),
                     "real_over_model": round(r["real_sigma_m"] / r["model_sigma_m"], 3)})
    ratios = np.array([row["real_over_sim"] for row in rows])
    grid = simulated_grid()
    sim_model = np.array([g["sim_over_model"] for g in grid])
    print(json.dumps({
        "real_patches": rows,
        "real_over_sim": {"min": float(ratios.min()), "median": float(np.median(ratios)), "max": float(ratios.max()),
                          "all_within_x2": bool(np.all((ratios >= 0.5) & (ratios <= 2.0)))},
        "simulated_planes": grid,
        "sim_over_model": {"min": float(sim_model.min()), "max": float(sim_model.max())},
    }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
