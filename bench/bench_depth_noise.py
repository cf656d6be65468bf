"""Realism of the virtual Kinect's depth against real Kinect depth, side by side.

Real Kinect v1 frames (../shared/data/depth; no real Kinect v2 frames could be obtained, so v2
is checked against the published figures):
- plane residuals by distance and angle: for every planar patch (floors and walls) fit the
  plane (open3d RANSAC on the cropped patch, least squares on the inliers) and measure the
  depth residual's σ; render the same plane with a virtual Kinect v1 of the same intrinsics
  (with its effects: corner distortion) and measure it the same way; and evaluate the model's
  σ_z (Nguyen et al. 2012) at the inliers' depths and angles.  The reference in the same run
  is the model: real/model and sim/model;
- dropout rate by angle: the share of the patch's pixels with no reading, real and simulated;
- flying pixels per edge metre (`flying_pixel_rate`) in every real frame, and in simulated v1
  and v2 frames of the studio with the board and its holder, effects on and off.
Kinect v2 (published / measured figures): frame-to-frame σ over the centre model (Fankhauser
et al. 2015) by image radius in simulated empty-room frames, effects on and off, beside the
real v2 recording's 2.3× (ρ 0.8–1.0) and 4.8× (corners) of project issue 10.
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
from gtcapture.depth_model import axial_sigma_m
from gtcapture.sim.board import board_mesh, holder_meshes, sample_board_pose
from gtcapture.sim.depth_noise import flying_pixel_rate, temporal_sigma_by_radius
from gtcapture.sim.kinect import kinect_intrinsics, place_cameras, plane_realism, simulated_plane_noise, studio_cameras
from gtcapture.sim.sensor_effects import (
    EDGE_NOISE_CORNER,
    EDGE_NOISE_RING,
    SensorEffects,
    default_effects,
    normalised_radius,
)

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


RADIUS_BINS = ((0.0, 0.4), (EDGE_NOISE_RING[0], EDGE_NOISE_RING[1]), (EDGE_NOISE_CORNER[0], 2.0))
REAL_FRAMES = ["real_kinect_v1/TUM_depth.png", "real_kinect_v1/NYU_depth.pgm",
               *[PCL.format(stamp) for stamp in ("55.814212", "56.068683", "56.332395")]]


def edge_noise_growth(n_frames: int = 8) -> dict:
    """Frame-to-frame σ / model σ_z by image radius in simulated v2 empty-room frames."""
    intr = kinect_intrinsics("v2")
    rho = normalised_radius(intr)
    out = {"bins_rho": [list(b) for b in RADIUS_BINS],
           "real_v2_issue10": [1.0, EDGE_NOISE_RING[2], EDGE_NOISE_CORNER[1]]}
    on = default_effects("v2", intr)
    for name, effects in (("effects_on", on), ("effects_on_but_interference", on.without("interference")),
                          ("effects_off", SensorEffects())):
        cam = studio_cameras(place_cameras(), "v2", rng=np.random.default_rng(3), effects=effects)["cam0"]
        z, theta = cam.render_clean([]), cam.incidence_clean([])
        model = np.nan_to_num(axial_sigma_m(cam.noise, z, theta), nan=0.0)
        frames = np.stack([cam.render_m([], np.random.default_rng(k)) for k in range(n_frames)])
        out[name] = [round(r, 3) for r in temporal_sigma_by_radius(frames, model, rho, RADIUS_BINS)]
    return out


def flying_pixels(real_images) -> dict:
    """Flying pixels per edge metre: every real v1 frame, and studio frames of a held board."""
    real = []
    for rel, img in real_images:
        r = flying_pixel_rate(img.depth_mm.astype(np.float64) * img.intrinsics.depth_scale_m, img.intrinsics.fx)
        real.append({"file": rel, **{k: round(v, 3) for k, v in r.items()}})
    sim = []
    for model in ("v1", "v2"):
        for name, effects in (("effects_on", None), ("effects_off", SensorEffects())):
            cams = studio_cameras(place_cameras(), model, rng=np.random.default_rng(5), effects=effects)
            T = sample_board_pose(0, cams, np.random.default_rng(6), (1.2, 0.9))
            meshes = [board_mesh().apply_transform(T)] + holder_meshes(T, (1.2, 0.9))
            rates = [flying_pixel_rate(cam.render_m(meshes, np.random.default_rng(7)), cam.intrinsics.fx)
                     for cam in cams.values()]
            sim.append({"model": model, "effects": name,
                        "per_edge_m": round(float(np.mean([r["per_edge_m"] for r in rates])), 3),
                        "missing_per_edge_m": round(float(np.mean([r["missing_per_edge_m"] for r in rates])), 3)})
    return {"real_v1": real, "simulated_studio": sim}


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
                     "real_dropout": round(r["real_dropout"], 4), "sim_dropout": round(r["sim_dropout"], 4),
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
        "flying_pixels": flying_pixels([(rel, read_depth(DATA / rel)) for rel in REAL_FRAMES]),
        "v2_edge_noise_over_centre_model": edge_noise_growth(),
    }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
