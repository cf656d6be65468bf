"""Rendering speed of the virtual Kinects: two v2 cameras, a body-sized mesh, the studio.

The project's own body surface (gtcapture.sim.body_surface, ≈ 12k triangles) walks and turns
through the capture volume in the default studio; both cameras of `place_cameras()` render it.
Measured in the same run, per camera frame (median):
- `DepthCamera.render` — ray casting (cached studio + the body's image rectangle) and the
  whole noise model, uint16 mm out;
- `render_clean` — ray casting only;
- reference: the obvious implementation — a new RaycastingScene of studio + body and a full
  cast of open3d's own pinhole rays for every pixel each frame, no noise;
- PNG encoding of the frame (cv2), which a recording adds.
Frames/s for the camera pair is compared with the real-time budget: 30 Hz × 2 cameras.  CPU
time (all threads; open3d casts on every core) is printed beside wall time: on a shared
machine it is the steadier figure.

    .venv/bin/python bench/bench_render.py [--frames 60]
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np
import open3d as o3d
import trimesh

from gtcapture.frames import invert_transform, make_transform
from gtcapture.sim.body_surface import BodySurface
from gtcapture.sim.kinect import KINECT_RATE_HZ, DepthCamera, kinect_intrinsics, place_cameras
from gtcapture.sim.studio import studio_scene


def body_at(body: BodySurface, k: int, n: int) -> trimesh.Trimesh:
    """The T-pose body walking from x = −0.8 to 0.8 m while turning ±45°."""
    s = k / max(n - 1, 1)
    angle = np.deg2rad(45.0) * np.sin(2 * np.pi * s)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    T = make_transform(R, [-0.8 + 1.6 * s, 0.0, 0.3 * np.sin(np.pi * s)])
    return trimesh.Trimesh(body.rest_vertices_world @ R.T + T[:3, 3], body.faces, process=False)


def naive_full_cast(camera: DepthCamera, meshes: list[trimesh.Trimesh]) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    intr = camera.intrinsics
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(intr.K), o3d.core.Tensor(invert_transform(camera.T_world_cam)), intr.width, intr.height)
    return scene.cast_rays(rays)["t_hit"].numpy()


def median_ms(fn, n: int) -> tuple[float, float]:
    """Median wall time and median CPU time (all threads) of fn(k), k = 0..n−1, in ms."""
    wall, cpu = [], []
    for k in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(k)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def per_camera(fn, cameras, n: int) -> tuple[float, float]:
    """Mean over cameras of median_ms(lambda k: fn(camera, k))."""
    ms = np.array([median_ms(lambda k: fn(cam, k), n) for cam in cameras])
    return tuple(ms.mean(axis=0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="frames per camera and per method")
    args = parser.parse_args()
    n = args.frames
    rng = np.random.default_rng(0)
    intr = kinect_intrinsics("v2")
    cameras = [DepthCamera(intr, T, "v2") for T in place_cameras().values()]
    studio = studio_scene()
    body = BodySurface.build()
    bodies = [body_at(body, k, n) for k in range(n)]
    for cam in cameras:  # warm-up: builds each camera's cached studio depth
        cam.render([bodies[0]], rng)

    render, render_cpu = per_camera(lambda cam, k: cam.render([bodies[k]], rng), cameras, n)
    clean, clean_cpu = per_camera(lambda cam, k: cam.render_clean([bodies[k]]), cameras, n)
    naive, naive_cpu = per_camera(lambda cam, k: naive_full_cast(cam, studio + [bodies[k]]), cameras, n)
    frame = cameras[0].render([bodies[n // 2]], rng)
    png, _ = median_ms(lambda k: cv2.imencode(".png", frame), n)
    valid = float(np.mean(frame > 0))

    per_pair_ms = 2 * render
    budget_pair_hz = KINECT_RATE_HZ
    print(json.dumps({
        "cameras": 2, "model": "v2", "resolution": [intr.width, intr.height],
        "body_triangles": int(len(body.faces)), "studio_triangles": int(sum(len(m.faces) for m in studio)),
        "frames_per_camera": n, "valid_pixel_fraction": round(valid, 3),
        "render_ms_per_camera_frame": round(render, 2), "render_cpu_ms": round(render_cpu, 2),
        "render_clean_ms_per_camera_frame": round(clean, 2), "render_clean_cpu_ms": round(clean_cpu, 2),
        "reference_naive_full_cast_ms": round(naive, 2), "reference_naive_full_cast_cpu_ms": round(naive_cpu, 2),
        "png_encode_ms": round(png, 2),
        "pair_frames_per_s": round(1e3 / per_pair_ms, 2),
        "pair_frames_per_s_with_png": round(1e3 / (per_pair_ms + 2 * png), 2),
        "realtime_budget_pair_frames_per_s": budget_pair_hz,
        "realtime_ratio": round(1e3 / per_pair_ms / budget_pair_hz, 3),
        "clean_speedup_vs_naive": round(naive / clean, 2),
    }, indent=2))


if __name__ == "__main__":
    main()
