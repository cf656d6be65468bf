"""Person segmentation and skeleton fit on a few rendered frames of the simulator's body surface
(a different body shape from the fitter's capsules) seen by two virtual Kinects in the studio."""

import numpy as np
import pytest

from gtcapture.fit.person import FLOOR_MARGIN_M, pair_frames
from gtcapture.fit.skeleton import fit_sequence
from gtcapture.layout import DepthStream
from gtcapture.sim.kinect import kinect_intrinsics
from tests.synthetic import BODY_DIMS as DIMS
from tests.synthetic import BODY_ROOT_M as ROOT_M
from tests.synthetic import JOINT_INDEX as IDX
from tests.synthetic import depth_trial
from tests.synthetic import person_segmenter as segmenter


def test_segmentation_keeps_the_person_only(rendered):
    cameras, empty, depth, p = rendered
    pts = segmenter(cameras, empty).segment(depth[0])
    assert len(pts) > 1000
    assert pts[:, 1].min() > FLOOR_MARGIN_M
    # everything lies within the T-pose's reach of the subject's vertical axis and below the head top
    horizontal = np.linalg.norm(pts[:, [0, 2]] - ROOT_M[[0, 2]], axis=1)
    reach_m = sum(DIMS.length_m(k) for k in ("shoulder_half_width", "arm", "forearm", "hand"))
    assert horizontal.max() < reach_m + 0.05
    assert pts[:, 1].max() < DIMS.height_m + 0.03
    # both arms are there: points near each wrist
    for wrist in ("LHand", "RHand"):
        assert np.min(np.linalg.norm(pts - p[0, IDX[wrist]], axis=1)) < 0.06


def test_fit_follows_the_pose(rendered):
    cameras, empty, depth, p_true = rendered
    seg = segmenter(cameras, empty)
    fit = fit_sequence([seg.segment(d) for d in depth])
    assert abs(fit.dims.height_m - DIMS.height_m) < 0.05
    err_cm = 100 * np.linalg.norm(fit.joint_positions_m() - p_true, axis=-1)
    body = [IDX[j] for j in ("Hip", "Chest", "Head", "LShoulder", "LForearm", "LHand", "RShoulder", "RForearm",
                             "RHand", "LShin", "RShin", "LFoot", "RFoot")]
    assert err_cm[:, body].mean() < 5.0, err_cm[:, body].mean(axis=0)
    assert err_cm[:, body].max() < 12.0, err_cm[:, body].max(axis=0)
    assert np.all(fit.inlier_fraction > 0.8)


def test_pair_frames_picks_the_nearest(tmp_path):
    intr = kinect_intrinsics("v2")
    streams = {c: DepthStream(tmp_path / c, intr) for c in ("cam0", "cam1")}
    blank = np.zeros((intr.height, intr.width), np.uint16)
    for i, t in enumerate([10.0, 10.033, 10.067]):
        streams["cam0"].write_frame(i, blank, t, t)
    for i, t in enumerate([10.01, 10.05, 10.06, 10.2]):
        streams["cam1"].write_frame(i, blank, t, t)
    for s in streams.values():
        s.close()
    pairs = pair_frames(streams)
    assert list(pairs.frames["cam1"]) == [0, 1, 2]
    np.testing.assert_allclose(pairs.gap_s, [0.01, 0.017, 0.007], atol=1e-9)
    # signed: cam1's frame after cam0's, after, before
    np.testing.assert_allclose(pairs.camera_offset_s["cam1"], [0.01, 0.017, -0.007], atol=1e-9)
    np.testing.assert_array_equal(pairs.camera_offset_s["cam0"], 0.0)


def test_ground_truth_files_round_trip(tmp_path, rendered):
    from gtcapture.bvh_parse import read_bvh
    from gtcapture.cli.fit import write_ground_truth
    from gtcapture.fit.skeleton import SequenceFit, tpose_parameters
    from gtcapture.layout import Session
    from gtcapture.stage_files import read_confidence_csv

    cameras, _, _, _ = rendered
    trial = Session.create(tmp_path / "s", {c: cam.intrinsics for c, cam in cameras.items()}).create_trial("t1")
    x = np.stack([tpose_parameters([0.0, 0.9 + 0.01 * k, 0.0]) for k in range(3)])
    fit = SequenceFit(DIMS, x, np.array([500, 40, 600]), np.array([0.008, np.nan, 0.009]), np.array([0.9, 0.0, 0.95]))
    t_host_s = np.float64(30434.1) + np.array([0.0, 0.0334, 0.0667])
    write_ground_truth(trial, fit, t_host_s)
    table = read_confidence_csv(trial.confidence_path)
    assert list(table) == ["frame", "t_host_s", "mean_residual_mm", "inlier_fraction", "n_points", "damaged"]
    np.testing.assert_array_equal(table["frame"], [0, 1, 2])
    np.testing.assert_array_equal(table["t_host_s"], t_host_s)
    assert np.isnan(table["mean_residual_mm"][1]) and table["inlier_fraction"][1] == 0.0
    bvh = read_bvh(trial.gt_dir / "skeleton.bvh")
    assert bvh.n_frames == 3
    np.testing.assert_allclose(bvh.motion[:, 1], x[:, 1], atol=1e-6)
    with pytest.raises(FileExistsError):
        write_ground_truth(trial, fit, t_host_s)


def _held_fit(clouds, *, height_m=None, progress=None):
    """A stand-in for fit_sequence (the fit itself is tested above, and costs seconds a frame):
    the T-pose at the cloud's centre, held like fit_sequence holds it where a frame has no person."""
    from gtcapture.fit.skeleton import MIN_POINTS, SequenceFit, tpose_parameters

    xs, n = [], []
    for c in clouds:
        if len(c) >= MIN_POINTS or not xs:
            x = tpose_parameters(c.mean(axis=0) if len(c) else np.zeros(3))
        xs.append(x)
        n.append(len(c))
        progress()
    k = len(xs)
    return SequenceFit(DIMS, np.array(xs), np.array(n), np.full(k, 0.01), np.ones(k))


def test_a_damaged_depth_frame_is_skipped_and_flagged_not_fatal(tmp_path, rendered, capsys, monkeypatch):
    from gtcapture.bvh_parse import read_bvh
    from gtcapture.cli import fit as fit_cli
    from gtcapture.cli import main
    from gtcapture.stage_files import read_confidence_csv

    monkeypatch.setattr(fit_cli, "fit_sequence", _held_fit)  # the v1 fitter, held poses
    trial = depth_trial(tmp_path, rendered)
    n = len(trial.kinect("cam0").frames())
    victim = trial.kinect("cam1").frame_path(7)
    victim.write_bytes(victim.read_bytes()[:2000])  # truncated mid-file
    assert main(["fit", str(trial.path), "--model", "capsules-v1", "--quiet"]) == 0
    assert "(1 damaged, skipped)" in capsys.readouterr().out
    table = read_confidence_csv(trial.confidence_path)
    assert set(table) == {"frame", "t_host_s", "mean_residual_mm", "inlier_fraction", "n_points", "damaged"}
    assert len(table["frame"]) == n
    assert table["damaged"].tolist() == [1.0 if i == 7 else 0.0 for i in range(n)]
    assert table["n_points"][7] == 0 and table["n_points"][8] > 1000  # the fit goes on after it
    assert trial.meta["provenance"]["gt/skeleton.bvh"]["settings"]["damaged_frames"] == 1
    # a damaged first frame: the fit starts at the first readable one, which the frames before take
    first = trial.kinect("cam0").frame_path(0)
    first.write_bytes(first.read_bytes()[:-1])
    assert main(["fit", str(trial.path), "--model", "capsules-v1", "--quiet", "--force"]) == 0
    table = read_confidence_csv(trial.confidence_path)
    assert np.flatnonzero(table["damaged"]).tolist() == [0, 7] and table["n_points"][0] == 0
    motion = read_bvh(trial.gt_dir / "skeleton.bvh").motion
    np.testing.assert_array_equal(motion[0], motion[1])


def test_too_many_damaged_frames_are_refused_before_the_fit(tmp_path, rendered, capsys):
    from gtcapture.cli import main

    trial = depth_trial(tmp_path, rendered)
    for i in (2, 9, 13):
        trial.kinect("cam0").frame_path(i).write_bytes(b"\x89PNG\r\n\x1a\n")
    assert main(["fit", str(trial.path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "3 of 24 frame pairs" in err and "000002.png" in err
    assert not (trial.gt_dir / "skeleton.bvh").exists()


def test_frames_are_timed_by_the_device_clock_without_the_arrival_jitter(tmp_path):
    """Host arrival = exposure + 30 ms + half-normal jitter (σ 2 ms, as the simulated Kinect):
    the pairs' times are the exposures + 30 ms on the host clock, without the jitter."""
    from gtcapture.fit.person import steady_host_times
    rng = np.random.default_rng(4)
    intr = kinect_intrinsics("v2")
    stream = DepthStream(tmp_path / "cam0", intr)
    blank = np.zeros((intr.height, intr.width), np.uint16)
    t_exposure = 50.0 + np.arange(90) / 30.0  # on the host clock
    t_host = t_exposure + 0.030 + np.abs(rng.normal(0.0, 0.002, 90))
    for i in range(90):
        stream.write_frame(i, blank, 7.0 + (t_exposure[i] - 50.0) * (1 + 40e-6), t_host[i])  # device clock 40 ppm fast
    stream.close()
    steady = steady_host_times(stream.frames())
    assert np.abs(steady - (t_exposure + 0.030)).max() < 0.0005  # the least of 90 delays is within 0.5 ms of none
    assert np.abs(t_host - (t_exposure + 0.030)).mean() > 0.001
    pairs = pair_frames({"cam0": stream}, {"cam0": 0.030})
    np.testing.assert_allclose(pairs.t_host_s, steady - 0.030, atol=1e-12)
