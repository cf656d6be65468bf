"""A learned correction of the joint angles: per joint, a ridge regression (numpy) from features
of the IMU-only estimates to the residual rotation the truth says they miss.

Base estimate: the redundancy method's joint rotations q_red (fusion/redundancy.py).  For joint j
at each sample the features are (JOINT_FEATURES, 22 with the constant):
- the rotation vectors of the paper's estimate q_paper and of q_red (rad, 3 + 3);
- the joint's rotation rate ω (rad/s, child frame, central difference of q_paper over ±RATE_DT_S),
  squashed as v = tanh(ω / RATE_SCALE_RADPS) (3) — fabric play makes the sensor lag the limb
  against the direction of motion (gtcapture.sim's backlash, paper Sec. IV-A);
- a memory of that direction, the causal low-pass of v over MEMORY_TAU_S (3): after the limb
  stops, the sensor stays where the play left it;
- the products r_paper ⊗ v (9): the lag's direction depends on the pose;
- a constant.
The target is the residual r = log(q_redᵀ q_true) (rad, child frame); the corrected joint is
q_red ⊗ exp(r̂).  Features are standardised with the training mean and scale; ridge penalty
alpha · n_samples.

Model file (`save_model` / `load_model`, .npz, a few kB): format "gtcapture-joint-correction",
version, feature_names, joint names, mean (12, F), scale (12, F), coef (12, F, 3), alpha, and
trained_on — a JSON text naming every training trial (session, trial id, motion, subject, seed)
and the number of samples, so a model says what it was trained on.

What it assumes: the garment, sensor layout and displacement behaviour of the training data;
it cannot know a trial's own T-pose error or a slip's size, only the systematic part (play,
pose-dependent bias).  It fails outside its training distribution (other garments, other
subjects' fit of the garment) — test it on held-out subjects, seeds and motions.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from gtcapture import atomic
from gtcapture.body import PAPER_JOINTS
from gtcapture.errors import FormatError, InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

MODEL_FORMAT = "gtcapture-joint-correction"
MODEL_VERSION = 1
RATE_DT_S = 0.05
RATE_SCALE_RADPS = 1.0
MEMORY_TAU_S = 0.5
DEFAULT_ALPHA = 1e-3
JOINT_FEATURES = (
    [f"paper_r{a}" for a in "xyz"] + [f"red_r{a}" for a in "xyz"] + [f"v{a}" for a in "xyz"]
    + [f"mem_v{a}" for a in "xyz"] + [f"paper_r{a}*v{b}" for a in "xyz" for b in "xyz"] + ["one"]
)


def _rotvec(q_xyzw: np.ndarray) -> np.ndarray:
    """(…, 4) → (…, 3) rotation vectors; NaN quaternions give NaN."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    ok = np.all(np.isfinite(q), axis=-1)
    out = np.full(q.shape[:-1] + (3,), np.nan)
    out[ok] = Rotation.from_quat(q[ok]).as_rotvec()
    return out


def joint_features(t_s: np.ndarray, q_paper_xyzw: np.ndarray, q_red_xyzw: np.ndarray) -> np.ndarray:
    """Features (N, 12, F) (F = len(JOINT_FEATURES)) of every joint and sample.

    t_s (N,) s uniform; q_paper_xyzw, q_red_xyzw (N, 12, 4) x,y,z,w joint rotations of the paper
    and redundancy methods.  NaN where an estimate is NaN.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    n = len(t_s)
    if np.shape(q_paper_xyzw) != (n, len(PAPER_JOINTS), 4) or np.shape(q_red_xyzw) != (n, len(PAPER_JOINTS), 4):
        raise InputError(f"joint rotations must be (N={n}, {len(PAPER_JOINTS)}, 4), got "
                         f"{np.shape(q_paper_xyzw)} and {np.shape(q_red_xyzw)}")
    if n < 2:
        raise InputError("joint features need ≥ 2 samples")
    rate_hz = (n - 1) / (t_s[-1] - t_s[0])
    k = max(1, int(round(RATE_DT_S * rate_hz)))
    q = np.asarray(q_paper_xyzw, dtype=np.float64)
    ahead = np.concatenate([q[k:], np.repeat(q[-1:], k, axis=0)])
    behind = np.concatenate([np.repeat(q[:1], k, axis=0), q[:-k]])
    omega = _rotvec(quat_multiply_xyzw(quat_conjugate_xyzw(behind), ahead)) * (rate_hz / (2 * k))
    v = np.tanh(omega / RATE_SCALE_RADPS)
    alpha = 1.0 - np.exp(-1.0 / (MEMORY_TAU_S * rate_hz))
    memory = lfilter([alpha], [1.0, alpha - 1.0], np.nan_to_num(v), axis=0)
    r_paper = _rotvec(q)
    products = (r_paper[..., :, None] * v[..., None, :]).reshape(n, len(PAPER_JOINTS), 9)
    return np.concatenate([r_paper, _rotvec(q_red_xyzw), v, memory, products,
                           np.ones((n, len(PAPER_JOINTS), 1))], axis=-1)


def residual_rotvec(q_base_xyzw: np.ndarray, q_true_xyzw: np.ndarray) -> np.ndarray:
    """Training target (…, 3) rad: log(q_baseᵀ q_true), child frame (NaN where either is NaN)."""
    return _rotvec(quat_multiply_xyzw(quat_conjugate_xyzw(q_base_xyzw), q_true_xyzw))


@dataclass(frozen=True)
class CorrectionModel:
    """Fitted ridge correction: mean, scale (12, F); coef (12, F, 3); alpha; trained_on (dict)."""

    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    alpha: float
    trained_on: dict

    def predict_rotvec(self, features: np.ndarray) -> np.ndarray:
        """Residual rotation vectors (N, 12, 3) rad from features (N, 12, F)."""
        if features.shape[1:] != self.mean.shape:
            raise InputError(f"features must be (N, {self.mean.shape[0]}, {self.mean.shape[1]}), got {features.shape}")
        z = (features - self.mean) / self.scale
        return np.einsum("njf,jfk->njk", z, self.coef)

    def apply(self, q_red_xyzw: np.ndarray, features: np.ndarray) -> np.ndarray:
        """Corrected joint rotations (N, 12, 4) x,y,z,w: q_red ⊗ exp(predicted residual)."""
        pred = self.predict_rotvec(features)
        ok = np.all(np.isfinite(pred), axis=-1)
        corr = np.full(pred.shape[:-1] + (4,), np.nan)
        corr[ok] = Rotation.from_rotvec(pred[ok]).as_quat()
        return quat_multiply_xyzw(q_red_xyzw, corr)


def fit_correction(features: np.ndarray, residual: np.ndarray, *, alpha: float = DEFAULT_ALPHA,
                   trained_on: dict | None = None) -> CorrectionModel:
    """Ridge regression per joint.  features (M, 12, F), residual (M, 12, 3) rad (rows with NaN
    in either are left out, per joint).  alpha: penalty per sample on the standardised features."""
    X, Y = np.asarray(features, dtype=np.float64), np.asarray(residual, dtype=np.float64)
    if X.ndim != 3 or Y.shape != X.shape[:2] + (3,):
        raise InputError(f"features (M, 12, F) and residual (M, 12, 3) expected, got {X.shape} and {Y.shape}")
    n_j, n_f = X.shape[1:]
    mean, scale, coef = np.zeros((n_j, n_f)), np.ones((n_j, n_f)), np.zeros((n_j, n_f, 3))
    for j in range(n_j):
        ok = np.isfinite(X[:, j]).all(axis=1) & np.isfinite(Y[:, j]).all(axis=1)
        if ok.sum() < 10 * n_f:
            raise InputError(f"joint {PAPER_JOINTS[j].name}: {int(ok.sum())} valid training samples, "
                             f"need ≥ {10 * n_f}")
        x, y = X[ok, j], Y[ok, j]
        constant = x.std(axis=0) < 1e-12
        mean[j] = np.where(constant, 0.0, x.mean(axis=0))
        scale[j] = np.where(constant, 1.0, x.std(axis=0))
        z = (x - mean[j]) / scale[j]
        coef[j] = np.linalg.solve(z.T @ z + alpha * len(z) * np.eye(n_f), z.T @ y)
    return CorrectionModel(mean, scale, coef, float(alpha), dict(trained_on or {}))


def save_model(path: str | os.PathLike, model: CorrectionModel) -> Path:
    """Write the model file (module docstring)."""
    return atomic.write_npz(path, format=np.array(MODEL_FORMAT), version=np.array(MODEL_VERSION),
                            feature_names=np.array(JOINT_FEATURES), joints=np.array([j.child for j in PAPER_JOINTS]),
                            mean=model.mean.astype(np.float32), scale=model.scale.astype(np.float32),
                            coef=model.coef.astype(np.float32), alpha=np.array(model.alpha),
                            trained_on=np.array(json.dumps(model.trained_on, sort_keys=True)))


def load_model(path: str | os.PathLike) -> CorrectionModel:
    """Read a model file, checking its format, version, features and joints."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise FormatError(f"not a joint-correction model file ({e})", source=str(path)) from None
    with z:
        if "format" not in z or str(z["format"]) != MODEL_FORMAT:
            raise FormatError(f'expected format "{MODEL_FORMAT}"', source=str(path))
        if int(z["version"]) != MODEL_VERSION:
            raise FormatError(f"model version {int(z['version'])}, this software reads {MODEL_VERSION} "
                              f"(retrain with `gtcapture train`)", source=str(path))
        if list(z["feature_names"]) != JOINT_FEATURES or list(z["joints"]) != [j.child for j in PAPER_JOINTS]:
            raise FormatError("the model's features or joints differ from this software's", source=str(path))
        return CorrectionModel(z["mean"].astype(np.float64), z["scale"].astype(np.float64),
                               z["coef"].astype(np.float64), float(z["alpha"]), json.loads(str(z["trained_on"])))
