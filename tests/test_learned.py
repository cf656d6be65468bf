"""The learned joint-angle correction (fusion/learned.py): features, ridge fit, model file."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.kinematics import joint_rotations
from fusion.garment import load_garment
from fusion.learned import (
    IR_FEATURES,
    JOINT_FEATURES,
    CorrectionModel,
    backlash_states,
    MODEL_FORMAT,
    fit_correction,
    joint_features,
    joint_ir_m,
    joint_ir_sensors,
    load_model,
    residual_rotvec,
    save_model,
)
from fusion.samples import GarmentSamples
from gtcapture.body import PAPER_JOINTS, SEGMENTS
from gtcapture.errors import FormatError, InputError

N_J, N_F = 12, len(JOINT_FEATURES)


def test_features_follow_the_direction_of_motion():
    t = np.arange(0, 4, 0.01)
    angle = 0.5 * np.sin(2 * np.pi * 0.25 * t)  # the middle spine turning about z on a still hip
    q_seg = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), len(SEGMENTS), 1))
    q_seg[:, SEGMENTS.index("MiddleSpine")] = Rotation.from_rotvec(angle[:, None] * [0, 0, 1]).as_quat()
    q_joint = joint_rotations(q_seg)
    f = joint_features(t, q_seg, q_joint)
    assert f.shape == (len(t), N_J, N_F)
    rate = np.gradient(angle, t)
    moving = np.abs(rate) > 0.2
    assert np.all(np.sign(f[moving, 0, JOINT_FEATURES.index("vz")]) == np.sign(rate[moving]))
    assert np.allclose(f[:, 0, JOINT_FEATURES.index("paper_rz")], angle, atol=1e-9)
    # the child's play state: dragged forward (+1) while the angle rises by more than the play,
    # the parent's stays 0
    play = f[:, 0, JOINT_FEATURES.index("child_play10_z")]
    assert play[np.argmin(np.abs(t - 0.9))] == pytest.approx(1.0)
    assert play[np.argmin(np.abs(t - 2.9))] == pytest.approx(-1.0)
    assert np.all(f[:, 0, JOINT_FEATURES.index("parent_play10_z")] == 0.0)
    assert np.all(f[:, :, -1] == 1.0)


def test_backlash_states_follow_the_play():
    steps = np.concatenate([np.full(10, 0.1), np.full(3, -0.1), np.full(30, -0.1)])  # rad per sample
    b = backlash_states(steps, np.array([0.5]))[:, 0]
    assert b[4] == pytest.approx(1.0) and b[9] == 1.0  # 0.5 rad forward: at the stop
    assert b[12] == pytest.approx(0.4)  # 0.3 rad back: inside the play
    assert b[-1] == -1.0


def test_ridge_recovers_a_linear_correction(rng):
    X = rng.normal(size=(3000, N_J, N_F))
    X[..., -1] = 1.0
    W = rng.normal(0, 0.05, (N_J, N_F, 3))
    Y = np.einsum("njf,jfk->njk", X, W) + rng.normal(0, 1e-3, (3000, N_J, 3))
    model = fit_correction(X, Y, alpha=1e-8)
    assert np.allclose(model.predict_rotvec(X), Y, atol=5e-3)
    X_new = rng.normal(size=(10, N_J, N_F))
    X_new[..., -1] = 1.0
    assert np.allclose(model.predict_rotvec(X_new), np.einsum("njf,jfk->njk", X_new, W), atol=5e-3)


def test_applying_the_true_residual_gives_the_truth(rng):
    q_base = Rotation.random(20 * N_J, random_state=2).as_quat().reshape(20, N_J, 4)
    q_true = Rotation.random(20 * N_J, random_state=3).as_quat().reshape(20, N_J, 4)
    r = residual_rotvec(q_base, q_true)
    fixed = (Rotation.from_quat(q_base.reshape(-1, 4)) * Rotation.from_rotvec(r.reshape(-1, 3))).as_quat()
    assert np.allclose(np.abs(np.sum(fixed * q_true.reshape(-1, 4), axis=1)), 1.0)


def test_model_file_round_trip_and_refusals(tmp_path, rng):
    X = rng.normal(size=(500, N_J, N_F))
    model = fit_correction(X, rng.normal(0, 0.01, (500, N_J, 3)), trained_on={"summary": "synthetic"})
    path = save_model(tmp_path / "m.npz", model)
    back = load_model(path)
    assert back.trained_on == {"summary": "synthetic"}
    assert np.allclose(back.predict_rotvec(X), model.predict_rotvec(X), atol=1e-5)
    assert path.stat().st_size < 20_000
    (tmp_path / "bad.npz").write_bytes(b"not a model")
    with pytest.raises(FormatError, match="bad.npz"):
        load_model(tmp_path / "bad.npz")
    z = dict(np.load(path))
    z["version"] = np.array(99)
    np.savez(tmp_path / "v99.npz", **z)
    with pytest.raises(FormatError, match="version 99"):
        load_model(tmp_path / "v99.npz")
    z["version"] = np.array(1)  # fitted to the base before the elbows' twist was taken out
    np.savez(tmp_path / "v1.npz", **z)
    with pytest.raises(FormatError, match="version 1, this software reads 2"):
        load_model(tmp_path / "v1.npz")
    z["version"], z["format"] = np.array(1), np.array("other")
    np.savez(tmp_path / "other.npz", **z)
    with pytest.raises(FormatError, match=MODEL_FORMAT):
        load_model(tmp_path / "other.npz")


def test_too_little_training_data_is_refused(rng):
    with pytest.raises(InputError, match="valid training samples"):
        fit_correction(rng.normal(size=(20, N_J, N_F)), rng.normal(size=(20, N_J, 3)))


def test_cross_validation_leaves_unlearnable_joints_alone(rng):
    # joint 0: residual = a fixed function of the features (learnable); the others: a constant
    # offset per trial, unrelated to the features (a trial's own T-pose error) — not learnable
    n_groups, per = 6, 400
    X = rng.normal(size=(n_groups * per, N_J, N_F))
    X[..., -1] = 1.0
    groups = np.repeat(np.arange(n_groups), per)
    Y = np.repeat(rng.normal(0, 0.1, (n_groups, 1, 3)), per, axis=0) * np.ones((1, N_J, 1))
    W = rng.normal(0, 0.05, (N_F, 3))
    Y[:, 0] = X[:, 0] @ W
    model = fit_correction(X, Y, groups=groups)
    assert np.isfinite(model.alpha[0]) and np.isnan(model.alpha[1:]).all()
    assert np.all(model.coef[1:] == 0.0)
    assert model.trained_on["cross_validation"]["MiddleSpine"]["held_out_deg"] < 0.1


def test_applying_a_model_between_feature_samples(rng):
    t = np.arange(0, 2, 1 / 760.0)
    q_seg = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), len(SEGMENTS), 1))
    q_base = Rotation.random(N_J, random_state=6).as_quat()[None].repeat(len(t), axis=0)
    q_base[1000:1010, 3] = np.nan  # a gap in one joint
    r0 = np.radians(5.0) * np.array([0.0, 0.0, 1.0])
    coef = np.zeros((N_J, N_F, 3))
    coef[:, -1] = r0  # a constant correction (the constant feature standardises to itself)
    model = CorrectionModel(np.zeros((N_J, N_F)), np.ones((N_J, N_F)), coef, np.full(N_J, 1e-3), {})
    out = model.apply(t, q_seg, q_base)
    expected = (Rotation.from_quat(q_base[0]) * Rotation.from_rotvec(np.tile(r0, (N_J, 1)))).as_quat()
    ok = np.isfinite(out).all(axis=-1)
    assert np.allclose(np.abs(np.sum(out[ok] * np.broadcast_to(expected, out.shape)[ok], axis=-1)), 1.0)
    assert not ok[1000:1010, 3].any() and ok[:, [0, 1, 2, 4]].all()


def test_each_arm_and_leg_joint_reads_the_ir_sensor_of_its_limb():
    garment = load_garment()
    names = {s.id: s.name for s in garment.ir_sensors}
    read = {j.child: names.get(int(k)) for j, k in zip(PAPER_JOINTS, joint_ir_sensors(garment))}
    assert read["LShoulder"] == read["LForearm"] == "left_arm_torso"
    assert read["RShoulder"] == read["RForearm"] == "right_arm_torso"
    assert read["LThigh"] == read["LShin"] == "left_leg_inner" and read["RFoot"] == "right_foot"
    assert read["MiddleSpine"] is None and read["Head"] is None
    ir_mm = np.full((3, len(garment.ir_sensors)), np.nan)
    ir_mm[1, 0] = 42.0
    d = joint_ir_m(ir_mm, garment)
    assert d[1, [2, 3]] == pytest.approx([0.042, 0.042]) and np.isnan(np.delete(d, [2, 3], axis=1)).all()
    with pytest.raises(InputError, match="ir_mm"):
        joint_ir_m(ir_mm[:, :3], garment)


def test_ir_features_are_zero_out_of_range_and_the_distance_in_range(tmp_path, rng):
    t = np.arange(0, 2, 0.02)
    q_seg = Rotation.random(len(t) * len(SEGMENTS), random_state=4).as_quat().reshape(len(t), len(SEGMENTS), 4)
    q_base = joint_rotations(q_seg)
    d = np.full((len(t), N_J), np.nan)
    d[50:, 2] = 0.03
    f = joint_features(t, q_seg, q_base, d)
    assert f.shape == (len(t), N_J, N_F + len(IR_FEATURES))
    np.testing.assert_array_equal(f[..., :N_F], joint_features(t, q_seg, q_base))
    ir = f[..., N_F:]
    assert np.all(ir[:50] == 0.0) and np.all(np.delete(ir, 2, axis=1) == 0.0)
    assert np.all(ir[50:, 2, 0] == 1.0) and np.all(ir[50:, 2, 1] == 0.03)
    np.testing.assert_allclose(ir[50:, 2, 2:], 0.03 * f[50:, 2, :3])  # distance × the paper's rotation vector
    # a model trained with IR says so, keeps it through its file, and refuses to run without it
    X = rng.normal(size=(800, N_J, N_F + len(IR_FEATURES)))
    model = fit_correction(X, rng.normal(0, 0.01, (800, N_J, 3)))
    back = load_model(save_model(tmp_path / "ir.npz", model))
    assert back.uses_ir and back.feature_names == JOINT_FEATURES + IR_FEATURES
    with pytest.raises(InputError, match="IR"):
        back.apply(t, q_seg, q_base)
    assert np.isfinite(back.apply(t, q_seg, q_base, d)).all()


def test_ir_readings_are_held_onto_the_imu_clock():
    n_imu, ir_t = 2, np.array([0.0, 0.004, 0.008])
    s = GarmentSamples(np.arange(0.0, 0.01, 0.002), np.zeros((5, n_imu, 3)), np.zeros((5, n_imu, 3)),
                       np.zeros((5, n_imu, 3)), np.ones((5, n_imu), bool), ir_t,
                       np.array([[10.0], [np.nan], [30.0]]), np.array([[True], [True], [False]]))
    np.testing.assert_array_equal(s.ir_mm_at(np.array([-0.001, 0.0, 0.003, 0.005, 0.009]))[:, 0],
                                  [np.nan, 10.0, 10.0, np.nan, np.nan])
