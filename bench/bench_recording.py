"""Can one machine record two depth cameras, and how fast are recordings imported?

Frames: simulated 512×424 Kinect v2 depth of the studio with a moving box (realistic PNG sizes).
Measured in the same run:
- the recorder's writer path (PNG encode, atomic write with fsync, journal row) with two writer
  threads at once, as `gtcapture record` runs for two cameras: frames/s of the slower one, against
  a camera's 30 Hz: the ratio says how much slower the disk (or a busier CPU) could be before the
  recorder starts dropping frames;
- reading an Azure Kinect-style .mkv with gtcapture.matroska (scan + big-endian decode), against
  PyAV (FFmpeg's Matroska demuxer) reading the same packets.

    .venv/bin/python bench/bench_recording.py [--frames 120]
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import trimesh

from gtcapture.camera import CameraIntrinsics
from gtcapture.layout import DepthStream
from gtcapture.matroska import scan
from gtcapture.sim.kinect import DepthCamera, kinect_intrinsics, look_at

CAMERA_FPS = 30.0


def frames(n: int) -> list[np.ndarray]:
    cam = DepthCamera(kinect_intrinsics("v2"), look_at(np.array([0.0, 1.4, 3.0]), np.array([0.0, 1.0, 0.0])))
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        box = trimesh.creation.box((0.4, 0.6, 0.3))
        box.apply_translation([-0.8 + 1.6 * i / n, 1.0, 0.0])
        out.append(cam.render([box], rng))
    return out


def _write_all(imgs: list[np.ndarray], directory: Path, out: dict) -> None:
    """write_frame + one journal os.write per frame, as the recorder's writer thread does."""
    stream = DepthStream(directory, CameraIntrinsics(512, 424, 365.0, 365.0, 255.5, 211.5))
    stream.depth_dir.mkdir(parents=True)
    fd = os.open(directory / "journal.csv", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    t0 = time.perf_counter()
    for i, img in enumerate(imgs):
        stream.write_frame(i, img, i / 30, i / 30)
        os.write(fd, f"{i},{i / 30!r},{i / 30!r}\n".encode())
    out["s"] = time.perf_counter() - t0
    os.close(fd)
    out["bytes"] = sum(p.stat().st_size for p in stream.depth_dir.glob("*.png"))


def writer_fps(imgs: list[np.ndarray], directory: Path) -> tuple[float, float]:
    """Two writer threads at once: frames/s of the slower one, and the MB/s written by both."""
    results = [{}, {}]
    threads = [threading.Thread(target=_write_all, args=(imgs, directory / f"cam{k}", results[k])) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    slowest = max(r["s"] for r in results)
    return len(imgs) / slowest, sum(r["bytes"] for r in results) / slowest / 1e6


def write_mkv(imgs: list[np.ndarray], path: Path) -> None:
    from fractions import Fraction

    import av

    h, w = imgs[0].shape
    with av.open(str(path), "w", format="matroska", options={"allow_raw_vfw": "1"}) as c:
        s = c.add_mux_stream("rawvideo", width=w, height=h, time_base=Fraction(1, 1000))
        for i, img in enumerate(imgs):
            p = av.Packet(img.astype(">u2").tobytes())
            p.stream, p.pts, p.dts, p.time_base = s, i * 33, i * 33, Fraction(1, 1000)
            c.mux(p)


def read_ours(path: Path, h: int, w: int) -> int:
    mf = scan(path)
    n = 0
    for b in mf.blocks:
        np.frombuffer(mf.payload(b), dtype=">u2").reshape(h, w).astype(np.uint16)
        n += 1
    return n


def read_pyav(path: Path, h: int, w: int) -> int:
    import av

    n = 0
    with av.open(str(path)) as c:
        for packet in c.demux(video=0):
            if packet.size:
                np.frombuffer(bytes(packet), dtype=">u2").reshape(h, w).astype(np.uint16)
                n += 1
    return n


def best_of(fn, *args, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120)
    args = ap.parse_args()
    imgs = frames(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        fps, mb_s = writer_fps(imgs, Path(tmp))
        mkv = Path(tmp) / "rec.mkv"
        write_mkv(imgs, mkv)
        t_ours, n_ours = best_of(read_ours, mkv, 424, 512)
        t_av, n_av = best_of(read_pyav, mkv, 424, 512)
    print(json.dumps({
        "frames": args.frames,
        "writer_fps_per_camera_of_two": round(fps, 1), "writer_MB_s_both": round(mb_s, 2),
        "camera_fps": CAMERA_FPS, "writer_vs_camera": round(fps / CAMERA_FPS, 2),
        "mkv_read_fps": round(n_ours / t_ours, 1), "pyav_read_fps": round(n_av / t_av, 1),
        "mkv_read_vs_pyav": round(t_av / t_ours, 2),
    }))


if __name__ == "__main__":
    main()
