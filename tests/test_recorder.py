"""`gtcapture record` without hardware: a replay device plays simulated frames at 30 Hz into the
recorder; a slow disk drops (and counts) frames; a killed recording is recovered from its journal."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gtcapture.camera import CameraIntrinsics
from gtcapture.depth_devices import ReplayDevice, open_device
from gtcapture.depth_recorder import JOURNAL, CameraRecorder, Recorder, finish_stream, journal_path
from gtcapture.errors import InputError
from gtcapture.layout import DepthStream, Session
from tests.conftest import REPO_ROOT

N_FRAMES = 45  # 1.5 s at 30 Hz
RATE_HZ = 30.0


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A session whose board recording holds N_FRAMES simulated 160×120 frames on a 30 Hz device clock."""
    import trimesh

    from gtcapture.sim.kinect import DepthCamera, look_at

    intr = CameraIntrinsics(160, 120, 113.6, 113.6, 79.5, 59.5)
    session = Session.create(tmp_path_factory.mktemp("src") / "s", {"cam0": intr})
    cam = DepthCamera(intr, look_at(np.array([0.0, 1.4, 3.0]), np.array([0.0, 1.0, 0.0])))
    rng = np.random.default_rng(3)
    stream = session.board("cam0")
    for i in range(N_FRAMES):
        box = trimesh.creation.box((0.4, 0.6, 0.3))
        box.apply_translation([-0.8 + 0.035 * i, 1.0, 0.0])
        stream.write_frame(i, cam.render([box], rng), 100.0 + i / RATE_HZ, 5000.0 + i / RATE_HZ)
    stream.close()
    return stream


def _target(tmp_path, intr) -> DepthStream:
    return Session.create(tmp_path / "rec", {"cam0": intr}).recording("cam0", "trial:t1", source="test")


def test_replay_at_30_hz_records_every_frame_with_both_clocks(source, tmp_path):
    out = _target(tmp_path, source.intrinsics)
    summary = Recorder([CameraRecorder("cam0", open_device(f"replay:{source.path}"), out)]).run()
    cam = summary["cameras"]["cam0"]
    assert (cam["arrived"], cam["written"], cam["dropped"], cam["listed"]) == (N_FRAMES, N_FRAMES, 0, N_FRAMES)
    assert cam["device_lost"] == 0
    assert cam["fps"] == pytest.approx(RATE_HZ, rel=0.15)
    assert not journal_path(out).exists()
    table = out.validate()
    np.testing.assert_array_equal(table.frame, np.arange(N_FRAMES))
    np.testing.assert_array_equal(table.t_device_s, source.frames().t_device_s)  # the device's own stamps
    # host stamps taken at arrival: the replay held the device's 30 Hz
    assert np.median(np.diff(table.t_host_s)) == pytest.approx(1 / RATE_HZ, rel=0.2)
    assert abs(table.t_host_s[0] - time.time()) < 60
    for i in range(N_FRAMES):
        np.testing.assert_array_equal(out.read_frame(i), source.read_frame(i))


class SlowDisk(DepthStream):
    """A stream whose disk takes 0.1 s per frame (10 frames/s for a 30 Hz camera)."""

    def write_frame(self, frame, depth_mm, t_device_s, t_host_s):
        time.sleep(0.1)
        super().write_frame(frame, depth_mm, t_device_s, t_host_s)


def test_slow_disk_drops_frames_counts_them_and_never_stalls_capture(source, tmp_path):
    out = _target(tmp_path, source.intrinsics)
    slow = SlowDisk(out.path, out.intrinsics)
    device = ReplayDevice("replay", str(source.path))
    status = io.StringIO()
    summary = Recorder([CameraRecorder("cam0", device, slow, queue_frames=4)]).run(status_out=status,
                                                                                 status_every_s=0.5)
    cam = summary["cameras"]["cam0"]
    last = status.getvalue().strip().split("\r")[-1]
    assert re.fullmatch(r"cam0 +[\d.]+ fps +\d+ written +[1-9]\d* dropped +0 lost \| disk +[\d.]+ MB/s", last), last
    assert cam["arrived"] == N_FRAMES  # capture kept the camera's pace
    assert cam["dropped"] > 0 and cam["written"] + cam["dropped"] == N_FRAMES
    table = out.validate()
    assert len(table) == cam["written"]
    assert np.any(np.diff(table.frame) > 1)  # each drop is a gap in the frame numbers
    for i in table.frame[:5]:
        np.testing.assert_array_equal(out.read_frame(int(i)), source.read_frame(int(i)))
    # the device's spacing of the listed frames is a whole number of 30 Hz periods
    periods = np.diff(table.t_device_s) * RATE_HZ
    np.testing.assert_allclose(periods, np.round(periods), atol=1e-6)


# `gtcapture record` alone in a process of its own (the full parser would import every command's
# libraries first, seconds of start-up that a signal test does not need).
_RECORD_ONLY = ("import argparse, sys\n"
                "from gtcapture.cli import record\n"
                "p = argparse.ArgumentParser(prog='gtcapture')\n"
                "record.register(p.add_subparsers())\n"
                "args = p.parse_args(sys.argv[1:])\n"
                "sys.exit(args.func(args))\n")


def _record_cli(source, session):
    return subprocess.Popen([sys.executable, "-c", _RECORD_ONLY, "record", str(session), "--into", "trial:t1",
                             "--camera", f"cam0=replay:{source.path}", "--quiet"],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_frames(stream_dir, n, proc, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((stream_dir / "depth").glob("*.png"))) >= n:
            return
        time.sleep(0.02)
    raise AssertionError(f"fewer than {n} frames recorded in {stream_dir} (exit {proc.poll()})")


def test_killed_recording_keeps_every_finished_frame(source, tmp_path, capsys):
    session = tmp_path / "studio"
    proc = _record_cli(source, session)
    stream_dir = session / "trials" / "t1" / "kinect" / "cam0"
    _wait_for_frames(stream_dir, 10, proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (stream_dir / JOURNAL).is_file() and not (stream_dir / "frames.csv").exists()
    from gtcapture.cli import main
    assert main(["record", str(session), "--into", "trial:t1", "--recover"]) == 0
    stream = Session.open(session).trial("t1").kinect("cam0")
    table = stream.validate()
    assert len(table) >= 10
    for i in table.frame:
        np.testing.assert_array_equal(stream.read_frame(int(i)), source.read_frame(int(i)))
    # the finished recording is never reopened for writing
    assert main(["record", str(session), "--into", "trial:t1", "--camera", f"cam0=replay:{source.path}"]) == 2
    assert "already holds a recording" in capsys.readouterr().err


def test_ctrl_c_stops_cleanly(source, tmp_path):
    session = tmp_path / "studio"
    proc = _record_cli(source, session)
    stream_dir = session / "trials" / "t1" / "kinect" / "cam0"
    _wait_for_frames(stream_dir, 5, proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads(out)["cameras"]["cam0"]
    assert summary["dropped"] == 0 and summary["written"] == summary["listed"] >= 5
    assert summary["written"] < N_FRAMES  # it stopped before the replay ended
    assert not (stream_dir / JOURNAL).exists()
    assert len(DepthStream(stream_dir).validate()) == summary["written"]


def test_frames_the_device_lost_are_counted_from_its_clock(source, tmp_path):
    gappy = Session.create(tmp_path / "gappy", {"cam0": source.intrinsics}).board("cam0")
    kept = [i for i in range(20) if i not in (5, 11, 12)]  # the camera lost 3 frames
    for i in kept:
        gappy.write_frame(i, source.read_frame(i), 100.0 + i / RATE_HZ, 5000.0 + i / RATE_HZ)
    gappy.close()
    out = _target(tmp_path, source.intrinsics)
    summary = Recorder([CameraRecorder("cam0", open_device(f"replay:{gappy.path}"), out)]).run()
    cam = summary["cameras"]["cam0"]
    assert (cam["arrived"], cam["device_lost"], cam["dropped"]) == (len(kept), 3, 0)


def test_finish_stream_drops_a_torn_row_and_unwritten_frames(source, tmp_path):
    out = _target(tmp_path, source.intrinsics)
    for i in range(3):
        out.write_frame(i, source.read_frame(i), 1.0 + i, 2.0 + i)
    journal_path(out).write_text("frame,t_device_s,t_host_s\n0,1.0,2.0\n1,2.0,3.0\n5,6.0,7.0\n2,3.0,4")
    fin = finish_stream(out)
    assert (fin.frames, fin.torn_rows, fin.missing_pngs, fin.unlisted_pngs) == (2, 1, 1, 1)
    np.testing.assert_array_equal(DepthStream(out.path).frames().frame, [0, 1])


@pytest.mark.parametrize("spec, package", [("realsense", "pyrealsense2"), ("k4a:1", "pyk4a")])
def test_missing_device_library_is_named(monkeypatch, spec, package):
    monkeypatch.setitem(sys.modules, package, None)  # import then raises ImportError
    with pytest.raises(InputError, match=rf"needs the {package} package.*pip install"):
        open_device(spec)


def test_unknown_device_spec():
    with pytest.raises(InputError, match="unknown device 'kinect'"):
        open_device("kinect")
