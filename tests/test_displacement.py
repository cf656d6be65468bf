"""Sensor-displacement quantification (Eqs. 3–4) against the simulator's displaced mountings."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.alignment import resample_rotations
from fusion.displacement import _chain_from, displacement_summary, quantify_displacement
from fusion.filters import estimate_orientations
from fusion.garment import load_garment
from fusion.tpose import calibrate_segments, detect_tpose_window
from gtcapture.body import SEGMENTS
from gtcapture.sim.garment import simulate_garment
from gtcapture.sim.motion import procedural_motion
from tests.synthetic import geodesic_deg, true_q_earth_imu, window_on

GLOVE_SEGMENTS = ("LHand", "RHand")


@pytest.fixture(scope="module")
def garment():
    return load_garment()


@pytest.fixture(scope="module")
def displaced_trial(garment):
    """Upper-arm raises with the simulator's garment displacement on (up to ~50° on the arms)."""
    motion = procedural_motion("upper-arms", rng=np.random.default_rng(2), seconds=12.0, tpose_error_deg=0.0)
    return simulate_garment(motion, garment, np.random.default_rng(3))


def test_chain_reaches_every_segment_once():
    walk = _chain_from("Head")
    reached = ["Head"] + [SEGMENTS[dst] for _, _, dst, _ in walk]
    assert sorted(reached) == sorted(SEGMENTS) and len(walk) == 12


def hat_calibration(trial, q_earth_imu_on_truth_grid, **kw):
    s = trial.samples
    w = window_on(detect_tpose_window(s.t_s, s.gyr_radps, s.acc_mps2), trial.t_s)
    return calibrate_segments(q_earth_imu_on_truth_grid, w, **kw).q_seg_imu


def test_recovers_mountings_with_exact_truth(displaced_trial, garment):
    """Exact sensor orientations and joint angles: every mounting recovered to < 1° (the
    residual is the hat's own small slip, which Eq. 4 neglects)."""
    q_ei = true_q_earth_imu(displaced_trial)
    q_seg_imu = quantify_displacement(q_ei, displaced_trial.q_parent_child,
                                      hat_calibration(displaced_trial, q_ei, facing="north"), garment)
    err = geodesic_deg(q_seg_imu, displaced_trial.q_seg_imu)
    on_hands = [m.id for m in garment.imus if m.segment in GLOVE_SEGMENTS]
    assert np.isnan(err[:, on_hands]).all()
    body = np.setdiff1d(np.arange(len(garment.imus)), on_hands)
    assert np.nanmax(err[:, body]) < 1.0
    true_motion = geodesic_deg(displaced_trial.q_seg_imu, np.broadcast_to(displaced_trial.q_seg_imu[:1],
                                                                          displaced_trial.q_seg_imu.shape))
    assert np.nanmax(true_motion) > 20.0  # the test is not trivially satisfied by rigid mountings


def test_recovers_mountings_from_filtered_orientations(displaced_trial, garment):
    c = displaced_trial.clean
    q = resample_rotations(c.t_s, estimate_orientations(c.acc_mps2, c.gyr_radps, c.mag_uT, 760.0, beta=0.05),
                           displaced_trial.t_s)
    q_ref = hat_calibration(displaced_trial, q, facing="estimate", garment=garment)
    q_seg_imu = quantify_displacement(q, displaced_trial.q_parent_child, q_ref, garment)
    assert np.nanmean(geodesic_deg(q_seg_imu, displaced_trial.q_seg_imu)) < 1.0


def test_summary_per_segment_as_fig_11(displaced_trial, garment):
    truth = displaced_trial.q_seg_imu
    ref = truth[0]
    summary = displacement_summary(truth, ref, garment, imu_choice="robust")
    assert summary["euler_order"] == "ZXY"
    seg = summary["segments"]
    assert set(seg) == set(SEGMENTS)
    # the paper's Fig. 11: upper limbs displaced most, the torso least
    assert seg["LShoulder"]["geodesic_mean_deg"] > 3 * seg["MiddleSpine"]["geodesic_mean_deg"]
    # per sensor statistics agree with a direct computation
    i = seg["LForearm"]["imus"][0]
    delta = Rotation.from_quat(truth[:, i]) * Rotation.from_quat(ref[i]).inv()
    np.testing.assert_allclose(summary["imus"][i]["euler_std_deg"], delta.as_euler("ZXY", degrees=True).std(0))
    assert summary["imus"][i]["geodesic_max_deg"] == pytest.approx(np.degrees(delta.magnitude()).max())
