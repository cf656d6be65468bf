"""T-pose calibration and Eq. (2) joint angles against the simulator's truth (rigid sensors)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.alignment import resample_rotations
from fusion.filters import estimate_orientations
from fusion.garment import load_garment
from fusion.kinematics import (
    chordal_l1_mean,
    joint_angles,
    segment_imus,
    segment_orientations,
)
from fusion.tpose import calibrate_segments, detect_tpose_window
from gtcapture.body import PAPER_JOINTS, SEGMENTS
from gtcapture.errors import InputError
from gtcapture.frames import euler_deg_from_quat_xyzw
from gtcapture.sim.garment import Site, simulate_garment
from gtcapture.sim.motion import TPOSE_HOLD_S, procedural_motion
from tests.synthetic import geodesic_deg, true_q_earth_imu, window_on

RATE_HZ = 760.0
BETA = 0.05


@pytest.fixture(scope="module")
def garment():
    return load_garment()


@pytest.fixture(scope="module")
def rigid_trial(garment):
    """12 s of upper-arm raises after the 3 s T-pose, a perfect T-pose, sensors rigidly mounted."""
    motion = procedural_motion("upper-arms", rng=np.random.default_rng(0), seconds=12.0, tpose_error_deg=0.0)
    return simulate_garment(motion, garment, np.random.default_rng(1), displacement=None)


def test_tpose_window_is_the_held_pose(rigid_trial):
    s = rigid_trial.samples
    w = detect_tpose_window(s.t_s, s.gyr_radps, s.acc_mps2, valid=s.valid)
    assert w.t_start_s < 0.2 and TPOSE_HOLD_S - 0.6 < w.t_stop_s <= TPOSE_HOLD_S


def test_no_tpose_is_a_clear_error(rigid_trial):
    s = rigid_trial.samples
    moving = (s.t_s > TPOSE_HOLD_S + 0.5) & (s.t_s < TPOSE_HOLD_S + 3.0)
    with pytest.raises(InputError, match="no T-pose found"):
        detect_tpose_window(s.t_s[moving], s.gyr_radps[moving], s.acc_mps2[moving], source="imu.npz")


def test_eq2_is_exact_with_true_orientations(rigid_trial, garment):
    """With the simulator's own sensor orientations (true ENU, subject facing true north) the
    calibration and Eq. (2) reproduce the true joint angles to rounding."""
    q_ei = true_q_earth_imu(rigid_trial)
    s = rigid_trial.samples
    w = window_on(detect_tpose_window(s.t_s, s.gyr_radps, s.acc_mps2), rigid_trial.t_s)
    q_seg_imu = calibrate_segments(q_ei, w, facing="north").q_seg_imu
    q_pc = joint_angles(q_ei, q_seg_imu, garment)
    assert np.nanmax(geodesic_deg(q_pc, rigid_trial.q_parent_child)) < 1e-6


def test_facing_estimate_finds_the_declination(rigid_trial, garment):
    """The simulated subject faces true north; the field points to magnetic north, 15° east
    of it, so in the filter's frame the subject faces 15° west of north (ψ = +15°)."""
    c = rigid_trial.clean
    q = estimate_orientations(c.acc_mps2, c.gyr_radps, c.mag_uT, RATE_HZ, beta=BETA)
    w = detect_tpose_window(c.t_s, c.gyr_radps, c.acc_mps2)
    calib = calibrate_segments(q, w, facing="estimate", garment=garment)
    assert np.degrees(calib.facing_heading_rad) == pytest.approx(Site().declination_deg, abs=0.1)
    # the facing a fixed heading gives is used as is
    assert calibrate_segments(q, w, facing=0.25).facing_heading_rad == 0.25
    with pytest.raises(InputError, match="facing"):
        calibrate_segments(q, w, facing="south")


@pytest.mark.parametrize("which", ["clean", "samples"])
def test_joint_angles_match_truth(rigid_trial, garment, which):
    """Noise-free rigid sensors: mean error < 0.5°; with the LSM9DS0 noise, bias and
    quantisation: < 3° mean."""
    s = getattr(rigid_trial, which)
    q = estimate_orientations(s.acc_mps2, s.gyr_radps, s.mag_uT, RATE_HZ, beta=BETA, valid=s.valid)
    w = detect_tpose_window(s.t_s, s.gyr_radps, s.acc_mps2, valid=s.valid)
    q_seg_imu = calibrate_segments(q, w, facing="estimate", garment=garment).q_seg_imu
    q_pc = resample_rotations(s.t_s, joint_angles(q, q_seg_imu, garment), rigid_trial.t_s)
    err = geodesic_deg(q_pc, rigid_trial.q_parent_child)
    limit = 0.5 if which == "clean" else 3.0
    assert np.nanmean(err) < limit, np.nanmean(err, axis=0)
    assert np.isfinite(err).mean() > 0.99


def test_robust_segment_ignores_a_slipped_sensor(rigid_trial, garment):
    q_ei = true_q_earth_imu(rigid_trial)
    s = rigid_trial.samples
    w = window_on(detect_tpose_window(s.t_s, s.gyr_radps, s.acc_mps2), rigid_trial.t_s)
    q_seg_imu = calibrate_segments(q_ei, w, facing="north").q_seg_imu
    first = segment_imus(garment)["LShoulder"][0]
    assert len(segment_imus(garment, "robust")["LShoulder"]) >= 3
    slipped = q_ei.copy()
    after = rigid_trial.t_s > TPOSE_HOLD_S
    slipped[after, first] = (Rotation.from_quat(q_ei[after, first]) * Rotation.from_rotvec([0.0, 0.0, 0.6])).as_quat()
    k = SEGMENTS.index("LShoulder")
    one = segment_orientations(slipped, q_seg_imu, garment)[:, k]
    robust = segment_orientations(slipped, q_seg_imu, garment, imu_choice="robust")[:, k]
    truth = rigid_trial.q_world_seg[:, k]
    R_ew = Rotation.from_matrix(rigid_trial.R_earth_world)
    truth_earth = (R_ew * Rotation.from_quat(truth)).as_quat()
    assert np.nanmean(geodesic_deg(one[after], truth_earth[after])) > 30.0
    assert np.nanmax(geodesic_deg(robust[after], truth_earth[after])) < 1e-4


def test_chordal_l1_mean_properties():
    rng = np.random.default_rng(3)
    base = Rotation.random(5, random_state=4)
    noise = Rotation.from_rotvec(rng.normal(0, 0.01, (5 * 4, 3)))
    q = (Rotation.from_quat(np.repeat(base.as_quat(), 4, axis=0)) * noise).as_quat().reshape(5, 4, 4)
    q[:, 1] *= -1.0  # q ≡ −q
    m = chordal_l1_mean(q)
    # equivariance: rotating every input rotates the median
    q0 = Rotation.random(random_state=5)
    turned = (q0 * Rotation.from_quat(q.reshape(-1, 4))).as_quat().reshape(q.shape)
    assert geodesic_deg(chordal_l1_mean(turned), (q0 * Rotation.from_quat(m)).as_quat()).max() < 1e-4
    # close to the L2 mean for a tight cluster, and the median of 2 equal + 1 outlier is the pair
    assert geodesic_deg(m, np.array([Rotation.from_quat(s).mean().as_quat() for s in q])).max() < 1.0
    pair = np.stack([base.as_quat(), base.as_quat(), Rotation.random(5, random_state=6).as_quat()], axis=1)
    assert geodesic_deg(chordal_l1_mean(pair), base.as_quat()).max() < 1e-4
    # a NaN member is ignored; an all-NaN set gives NaN
    q_nan = q.copy()
    q_nan[:, 0] = np.nan
    assert np.all(np.isfinite(chordal_l1_mean(q_nan)))
    q_nan[0] = np.nan
    assert np.isnan(chordal_l1_mean(q_nan)[0]).all()


def test_imu_choice_rules(garment):
    first = segment_imus(garment)
    assert set(first) == set(SEGMENTS)
    for seg, (imu,) in first.items():
        assert garment.imus[imu].segment == seg and garment.imus[imu].role == "segment"
    other = next(m.id for m in garment.imus_on_segment("LShoulder") if m.id != first["LShoulder"][0])
    assert segment_imus(garment, {"LShoulder": other})["LShoulder"] == [other]
    with pytest.raises(InputError, match="not on segment"):
        segment_imus(garment, {"LShoulder": first["Head"][0]})
    with pytest.raises(InputError, match="imu_choice"):
        segment_imus(garment, "best")


def test_euler_and_resampling():
    q = Rotation.random(7, random_state=8).as_quat()
    np.testing.assert_allclose(euler_deg_from_quat_xyzw(q, "ZXY"), Rotation.from_quat(q).as_euler("ZXY", degrees=True))
    assert np.isnan(euler_deg_from_quat_xyzw(np.full((2, 4), np.nan), "ZXY")).all()
    t = np.arange(5.0)
    rv = np.stack([np.zeros(5), np.zeros(5), 0.2 * t], axis=1)
    q_src = Rotation.from_rotvec(rv).as_quat()[:, None]
    out = resample_rotations(t, q_src, np.array([0.5, 2.25, 9.0]))
    np.testing.assert_allclose(Rotation.from_quat(out[:2, 0]).as_rotvec()[:, 2], [0.1, 0.45], atol=1e-12)
    assert np.isnan(out[2]).all()


def test_fuse_cli_writes_orientations_and_joint_angles(rigid_trial, tmp_path):
    from gtcapture.camera import CameraIntrinsics
    from gtcapture.cli import main
    from gtcapture.layout import Session

    session = Session.create(tmp_path / "session", {"cam0": CameraIntrinsics(512, 424, 365.0, 365.0, 256.0, 212.0)})
    trial = session.create_trial("t1")
    s = rigid_trial.samples
    offset_s = 1000.0  # the trial clock is the host clock, not the simulator's true time
    s_host = type(s)(s.t_s + offset_s, s.acc_mps2, s.gyr_radps, s.mag_uT, s.valid, s.ir_t_s + offset_s, s.ir_mm,
                     s.ir_valid)
    s_host.save(trial.imu_path)
    assert main(["fuse", str(trial.path), "--beta", str(BETA)]) == 0
    with np.load(trial.wearable_dir / "orientations.npz") as z:
        np.testing.assert_array_equal(z["t_s"], s_host.t_s)
        assert z["q_earth_imu"].shape == s.acc_mps2.shape[:2] + (4,)
        assert z["tpose_window_s"][0] >= offset_s and str(z["filter"]) == "madgwick"
    import csv

    with open(trial.wearable_dir / "joint_angles.csv", newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], np.array(rows[1:], dtype=float)
    assert header[0] == "t_s" and len(header) == 1 + 12 * 7 and "LForearm_qw" in header and "LForearm_z_deg" in header
    np.testing.assert_allclose(body[:, 0], s_host.t_s, rtol=0, atol=1e-9)
    q_pc = np.stack([body[:, [header.index(f"{j}_q{c}") for c in "xyzw"]]
                     for j in ("MiddleSpine", "Head", "LShoulder", "LForearm", "RShoulder", "RForearm", "LThigh",
                               "LShin", "LFoot", "RThigh", "RShin", "RFoot")], axis=1)
    err = geodesic_deg(resample_rotations(body[:, 0] - offset_s, q_pc, rigid_trial.t_s), rigid_trial.q_parent_child)
    assert np.nanmean(err) < 3.0


def test_fuse_cli_reports_missing_samples(tmp_path, capsys):
    from gtcapture.camera import CameraIntrinsics
    from gtcapture.cli import main
    from gtcapture.layout import Session

    session = Session.create(tmp_path / "s", {"cam0": CameraIntrinsics(512, 424, 365.0, 365.0, 256.0, 212.0)})
    trial = session.create_trial("t1")
    assert main(["fuse", str(trial.path)]) == 2
    assert "imu.npz" in capsys.readouterr().err


def test_a_dead_sensor_is_left_uncalibrated(rigid_trial, garment):
    s = rigid_trial.clean
    q = estimate_orientations(s.acc_mps2, s.gyr_radps, s.mag_uT, RATE_HZ, beta=BETA)
    w = detect_tpose_window(s.t_s, s.gyr_radps, s.acc_mps2)
    dead = segment_imus(garment)["LShoulder"][0]
    q[:, dead] = np.nan
    calib = calibrate_segments(q, w, facing="estimate", garment=garment)
    assert np.isnan(calib.q_seg_imu[dead]).all() and np.isfinite(np.delete(calib.q_seg_imu, dead, 0)).all()
    q_pc = joint_angles(q, calib.q_seg_imu, garment)
    lost = [i for i, j in enumerate(PAPER_JOINTS) if "LShoulder" in (j.parent, j.child)]
    assert np.isnan(q_pc[:, lost]).all() and np.isfinite(np.delete(q_pc, lost, 1)).all()
    q[:] = np.nan
    with pytest.raises(InputError, match="no IMU has a valid orientation"):
        calibrate_segments(q, w)
