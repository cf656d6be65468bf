"""The learned joint-angle correction (fusion/learned.py): features, ridge fit, model file."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.learned import (
    JOINT_FEATURES,
    MODEL_FORMAT,
    fit_correction,
    joint_features,
    load_model,
    residual_rotvec,
    save_model,
)
from gtcapture.errors import FormatError, InputError

N_J, N_F = 12, len(JOINT_FEATURES)


def test_features_follow_the_direction_of_motion():
    t = np.arange(0, 4, 0.01)
    angle = 0.5 * np.sin(2 * np.pi * 0.25 * t)  # joint turning about z, +z at first
    q = Rotation.from_rotvec(angle[:, None] * [0, 0, 1]).as_quat()
    q = np.repeat(q[:, None], N_J, axis=1)
    f = joint_features(t, q, q)
    assert f.shape == (len(t), N_J, N_F)
    vz = f[:, 0, JOINT_FEATURES.index("vz")]
    rate = np.gradient(angle, t)
    moving = np.abs(rate) > 0.2
    assert np.all(np.sign(vz[moving]) == np.sign(rate[moving]))
    assert np.allclose(f[:, :, JOINT_FEATURES.index("paper_rz")], angle[:, None], atol=1e-9)
    assert np.all(f[:, :, -1] == 1.0)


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
    z["version"], z["format"] = np.array(1), np.array("other")
    np.savez(tmp_path / "other.npz", **z)
    with pytest.raises(FormatError, match=MODEL_FORMAT):
        load_model(tmp_path / "other.npz")


def test_too_little_training_data_is_refused(rng):
    with pytest.raises(InputError, match="valid training samples"):
        fit_correction(rng.normal(size=(20, N_J, N_F)), rng.normal(size=(20, N_J, 3)))
