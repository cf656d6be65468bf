"""A learned correction of the joint angles: per joint, a ridge regression (numpy) from features
of the IMU-only estimates to the residual rotation the truth says they miss.

Base estimate q_base: all IMUs of each segment (fusion/redundancy.py) with the knees made hinges
(fusion/hinge.py) and the arms' sleeve twist taken out at the elbows (fusion/elbow_twist.py),
`fusion.estimators.correction_inputs` — the "elbow_twist" method's estimate.  For joint j
at each sample the features are (JOINT_FEATURES, 31 with the constant):
- the rotation vectors of the paper's estimate q_paper and of q_base (rad, 3 + 3);
- the joint's rotation rate ω (rad/s, child frame, central difference of q_paper over ±RATE_DT_S),
  squashed as v = tanh(ω / RATE_SCALE_RADPS) (3);
- fabric play: a sleeve trails its limb until the limb has turned by the play, then is dragged
  (backlash; paper Sec. IV-A).  For the parent and the child segment, a backlash state per
  segment axis, b ← clip(b + Δθ / P, −1, 1) of the segment's own rotation increments Δθ
  (segment frame, from the paper's segment orientations), for two play widths P in
  PLAY_WIDTHS_DEG (2 segments × 3 axes × 2 = 12) — fixed priors on the size of a garment's
  play (the simulator implements the same backlash form; its play values are not read);
- the products r_paper ⊗ v (9): the error's direction depends on the pose;
- a constant;
- optionally (a model trained with `gtcapture train --ir`), the IR distance the joint's sensor
  reads (IR_FEATURES, 5): the IR sensor sewn on the joint's child segment, else on its parent
  (`joint_ir_sensors`: both shoulders and forearms read the arm-to-torso sensors, hips and
  knees the inner-thigh ones, ankles the shoe ones; the spine and head none).  A sensor rides on
  its sleeve, so it cannot tell a sleeve's twist from the arm's own rotation about the bone
  (the IMUs beside it share that twist); what it sees is where the sensor really is against
  the other body part — the arm's tilt towards the torso, the thigh's spread.  In range
  (≤ 200 mm) the limb is near that part, a narrow range of poses, where the distance a nominal
  body would give is close to linear in the joint rotation.  Features: in range (0/1), the
  distance (m), distance × r_paper (3), all 0 out of range — chosen over (in range, distance)
  and (in range, distance, in range × r_paper) by leave-one-subject-out cross-validation on the
  bench's training sessions (upper limbs held out 20.43° against 20.69° and 20.52°; 20.68°
  without IR).
The target is the residual r = log(q_baseᵀ q_true) (rad, child frame); the corrected joint is
q_base ⊗ exp(r̂).  Features are standardised with the training mean and scale; ridge penalty
alpha · n_samples.  With groups (one per simulated subject), alpha is chosen per joint from
ALPHAS by leave-one-group-out cross-validation, and a joint whose best held-out error is not below
the uncorrected one gets no correction at all (coefficients zero): a trial's own constant
offsets (its T-pose, its heading) cannot be learned, and fitting them would make unseen
trials worse.

Model file (`save_model` / `load_model`, .npz, a few kB): format "gtcapture-joint-correction",
version, feature_names (JOINT_FEATURES, or JOINT_FEATURES + IR_FEATURES), joint names,
mean (12, F), scale (12, F), coef (12, F, 3), alpha (12,), and trained_on — a JSON text
naming every training trial (session, trial id, motion, subject, seed) and the number of
samples, so a model says what it was trained on.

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
from scipy.spatial.transform import Rotation

from fusion.garment import Garment
from gtcapture import atomic
from gtcapture.body import PAPER_JOINTS, SEGMENTS
from gtcapture.errors import FormatError, InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

MODEL_FORMAT = "gtcapture-joint-correction"
# 2: the base estimate q_base takes the arms' sleeve twist out at the elbows (fusion/elbow_twist.py);
# a version-1 model was fitted to the residuals of a base without it and would correct the wrong thing
MODEL_VERSION = 2
RATE_DT_S = 0.05
RATE_SCALE_RADPS = 1.0
PLAY_WIDTHS_DEG = (10.0, 30.0)
FEATURE_RATE_HZ = 50.0  # features and predictions on this grid; the correction is interpolated between
DEFAULT_ALPHA = 1e-3
ALPHAS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)
JOINT_FEATURES = (
    [f"paper_r{a}" for a in "xyz"] + [f"base_r{a}" for a in "xyz"] + [f"v{a}" for a in "xyz"]
    + [f"{side}_play{int(w)}_{a}" for side in ("parent", "child") for w in PLAY_WIDTHS_DEG for a in "xyz"]
    + [f"paper_r{a}*v{b}" for a in "xyz" for b in "xyz"] + ["one"]
)
IR_FEATURES = ["ir_in_range", "ir_m"] + [f"ir_m*paper_r{a}" for a in "xyz"]
_SEG = {name: i for i, name in enumerate(SEGMENTS)}
_PARENT = np.array([_SEG[j.parent] for j in PAPER_JOINTS])
_CHILD = np.array([_SEG[j.child] for j in PAPER_JOINTS])


def _rotvec(q_xyzw: np.ndarray) -> np.ndarray:
    """(…, 4) → (…, 3) rotation vectors; NaN quaternions give NaN."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    ok = np.all(np.isfinite(q), axis=-1)
    out = np.full(q.shape[:-1] + (3,), np.nan)
    out[ok] = Rotation.from_quat(q[ok]).as_rotvec()
    return out


def _rate_radps(q_xyzw: np.ndarray, k: int, rate_hz: float) -> np.ndarray:
    """Body-frame rotation rate (N, …, 3) rad/s by central difference over ±k samples."""
    ahead = np.concatenate([q_xyzw[k:], np.repeat(q_xyzw[-1:], k, axis=0)])
    behind = np.concatenate([np.repeat(q_xyzw[:1], k, axis=0), q_xyzw[:-k]])
    return _rotvec(quat_multiply_xyzw(quat_conjugate_xyzw(behind), ahead)) * (rate_hz / (2 * k))


def backlash_states(increments_rad: np.ndarray, widths_rad: np.ndarray) -> np.ndarray:
    """Backlash (play) state of every signal: b ← clip(b + Δθ / P, −1, 1), from b = 0.

    increments_rad : (N, …) rotation increments per sample (NaN counts as 0); widths_rad : (W,)
    play widths.  Returns (N, …, W) in [−1, 1]: ±1 once the input has moved by the whole play
    in one direction, the sleeve being dragged; in between after a reversal.
    """
    steps = np.nan_to_num(np.asarray(increments_rad, dtype=np.float64))[..., None] / widths_rad
    out = np.empty(steps.shape)
    b = np.zeros(steps.shape[1:])
    for i, step in enumerate(steps):
        b = np.clip(b + step, -1.0, 1.0)
        out[i] = b
    return out


def joint_ir_sensors(garment: Garment) -> np.ndarray:
    """(12,) int, PAPER_JOINTS order: the IR sensor each joint reads — the one sewn on its child
    segment, else on its parent, −1 for none (module docstring)."""
    on = {s.segment: s.id for s in garment.ir_sensors}
    return np.array([on.get(j.child, on.get(j.parent, -1)) for j in PAPER_JOINTS])


def joint_ir_m(ir_mm: np.ndarray, garment: Garment) -> np.ndarray:
    """(N, 12) m: the distance each joint's IR sensor (`joint_ir_sensors`) reads, from ir_mm
    (N, R) mm; NaN where nothing is in range, the reading is missing, or the joint has none."""
    ir_mm = np.asarray(ir_mm, dtype=np.float64)
    if ir_mm.ndim != 2 or ir_mm.shape[1] != len(garment.ir_sensors):
        raise InputError(f"ir_mm must be (N, {len(garment.ir_sensors)}), got {ir_mm.shape}")
    k = joint_ir_sensors(garment)
    padded = np.concatenate([ir_mm, np.full((len(ir_mm), 1), np.nan)], axis=1)  # column −1: none
    return padded[:, k] / 1000.0


def joint_features(t_s: np.ndarray, q_earth_seg_paper_xyzw: np.ndarray, q_base_xyzw: np.ndarray,
                   ir_joint_m: np.ndarray | None = None) -> np.ndarray:
    """Features (N, 12, F) of every joint and sample: F = len(JOINT_FEATURES), and
    len(IR_FEATURES) more with ir_joint_m.

    t_s (N,) s uniform; q_earth_seg_paper_xyzw (N, 13, 4) x,y,z,w the paper's segment
    orientations (SEGMENTS order); q_base_xyzw (N, 12, 4) the base joint rotations (module docstring);
    ir_joint_m (N, 12) m, NaN = not in range (`joint_ir_m`).  NaN where an estimate is NaN.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    n = len(t_s)
    if np.shape(q_earth_seg_paper_xyzw) != (n, len(SEGMENTS), 4) or np.shape(q_base_xyzw) != (n, len(PAPER_JOINTS), 4):
        raise InputError(f"expected segment orientations (N={n}, {len(SEGMENTS)}, 4) and joint rotations "
                         f"({n}, {len(PAPER_JOINTS)}, 4), got {np.shape(q_earth_seg_paper_xyzw)} and {np.shape(q_base_xyzw)}")
    if n < 2:
        raise InputError("joint features need ≥ 2 samples")
    rate_hz = (n - 1) / (t_s[-1] - t_s[0])
    k = max(1, int(round(RATE_DT_S * rate_hz)))
    q_seg = np.asarray(q_earth_seg_paper_xyzw, dtype=np.float64)
    q = quat_multiply_xyzw(quat_conjugate_xyzw(q_seg[:, _PARENT]), q_seg[:, _CHILD])  # Eq. (2)
    v = np.tanh(_rate_radps(q, k, rate_hz) / RATE_SCALE_RADPS)
    play = backlash_states(_rate_radps(q_seg, k, rate_hz) / rate_hz, np.radians(PLAY_WIDTHS_DEG))  # (N, 13, 3, W)
    play = np.moveaxis(play, -1, -2).reshape(n, len(SEGMENTS), -1)  # (N, 13, W·3), width-major
    r_paper = _rotvec(q)
    products = (r_paper[..., :, None] * v[..., None, :]).reshape(n, len(PAPER_JOINTS), 9)
    parts = [r_paper, _rotvec(q_base_xyzw), v, play[:, _PARENT], play[:, _CHILD], products,
             np.ones((n, len(PAPER_JOINTS), 1))]
    if ir_joint_m is not None:
        if np.shape(ir_joint_m) != (n, len(PAPER_JOINTS)):
            raise InputError(f"ir_joint_m must be ({n}, {len(PAPER_JOINTS)}), got {np.shape(ir_joint_m)}")
        d = np.asarray(ir_joint_m, dtype=np.float64)
        near = np.isfinite(d)
        d0 = np.where(near, d, 0.0)[..., None]
        parts += [near[..., None].astype(np.float64), d0, d0 * r_paper]
    return np.concatenate(parts, axis=-1)


def feature_stride(t_s: np.ndarray) -> int:
    """Samples between feature rows: the rate of t_s (N,) s over FEATURE_RATE_HZ, at least 1."""
    rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0])
    return max(1, int(round(rate_hz / FEATURE_RATE_HZ)))


def _interp_nan(t_s: np.ndarray, t_pick_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation that is NaN wherever a bracketing value is NaN."""
    ok = np.isfinite(values)
    out = np.interp(t_s, t_pick_s[ok], values[ok]) if ok.any() else np.full(len(t_s), np.nan)
    bad = np.interp(t_s, t_pick_s, (~ok).astype(np.float64)) > 0
    out[bad] = np.nan
    return out


def residual_rotvec(q_base_xyzw: np.ndarray, q_true_xyzw: np.ndarray) -> np.ndarray:
    """Training target (…, 3) rad: log(q_baseᵀ q_true), child frame (NaN where either is NaN)."""
    return _rotvec(quat_multiply_xyzw(quat_conjugate_xyzw(q_base_xyzw), q_true_xyzw))


@dataclass(frozen=True)
class CorrectionModel:
    """Fitted ridge correction: mean, scale (12, F); coef (12, F, 3); alpha (12,) per joint (NaN:
    the joint is left uncorrected); trained_on (dict, with the cross-validation figures)."""

    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    alpha: np.ndarray
    trained_on: dict

    @property
    def uses_ir(self) -> bool:
        """Whether the model reads the IR distances (features JOINT_FEATURES + IR_FEATURES)."""
        return self.mean.shape[1] == len(JOINT_FEATURES) + len(IR_FEATURES)

    @property
    def feature_names(self) -> list[str]:
        return JOINT_FEATURES + IR_FEATURES if self.uses_ir else list(JOINT_FEATURES)

    def predict_rotvec(self, features: np.ndarray) -> np.ndarray:
        """Residual rotation vectors (N, 12, 3) rad from features (N, 12, F)."""
        if features.shape[1:] != self.mean.shape:
            raise InputError(f"features must be (N, {self.mean.shape[0]}, {self.mean.shape[1]}), got {features.shape}")
        z = (features - self.mean) / self.scale
        return np.einsum("njf,jfk->njk", z, self.coef)

    def apply(self, t_s: np.ndarray, q_earth_seg_paper_xyzw: np.ndarray, q_base_xyzw: np.ndarray,
              ir_joint_m: np.ndarray | None = None) -> np.ndarray:
        """Corrected joint rotations (N, 12, 4) x,y,z,w: q_base ⊗ exp(predicted residual).

        t_s (N,) s uniform; the inputs of `joint_features` (ir_joint_m (N, 12) m is required by a
        model that `uses_ir` and not read by one that does not).  Features and predictions are taken
        on every `feature_stride`-th sample and the predicted rotation vectors interpolated
        linearly in between (the correction changes slowly next to the motion itself).
        """
        t_s = np.asarray(t_s, dtype=np.float64)
        if self.uses_ir and ir_joint_m is None:
            raise InputError("this correction model reads the IR distances (trained with --ir): give ir_joint_m")
        pick = np.arange(0, len(t_s), feature_stride(t_s))
        if pick[-1] != len(t_s) - 1:
            pick = np.append(pick, len(t_s) - 1)
        ir = np.asarray(ir_joint_m)[pick] if self.uses_ir else None
        coarse = self.predict_rotvec(joint_features(t_s[pick], q_earth_seg_paper_xyzw[pick], q_base_xyzw[pick], ir))
        flat = coarse.reshape(len(pick), -1)
        pred = np.stack([_interp_nan(t_s, t_s[pick], flat[:, c]) for c in range(flat.shape[1])],
                        axis=-1).reshape(len(t_s), *coarse.shape[1:])
        ok = np.all(np.isfinite(pred), axis=-1)
        corr = np.full(pred.shape[:-1] + (4,), np.nan)
        corr[ok] = Rotation.from_rotvec(pred[ok]).as_quat()
        return quat_multiply_xyzw(q_base_xyzw, corr)


def _ridge(z: np.ndarray, y: np.ndarray, alpha: float) -> np.ndarray:
    return np.linalg.solve(z.T @ z + alpha * len(z) * np.eye(z.shape[1]), z.T @ y)


def _standardise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    constant = x.std(axis=0) < 1e-12
    return np.where(constant, 0.0, x.mean(axis=0)), np.where(constant, 1.0, x.std(axis=0))


def fit_correction(features: np.ndarray, residual: np.ndarray, *, groups: np.ndarray | None = None,
                   alpha: float = DEFAULT_ALPHA, trained_on: dict | None = None) -> CorrectionModel:
    """Ridge regression per joint.  features (M, 12, F), residual (M, 12, 3) rad (rows with NaN
    in either are left out, per joint).  groups (M,): the training subject of every row — with
    ≥ 2 groups, alpha is chosen per joint from ALPHAS by leave-one-group-out cross-validation and
    a joint the correction does not help on unseen groups is left uncorrected (module
    docstring); without, `alpha` (penalty per sample on the standardised features) is used."""
    X, Y = np.asarray(features, dtype=np.float64), np.asarray(residual, dtype=np.float64)
    if X.ndim != 3 or Y.shape != X.shape[:2] + (3,):
        raise InputError(f"features (M, 12, F) and residual (M, 12, 3) expected, got {X.shape} and {Y.shape}")
    groups = None if groups is None else np.asarray(groups)
    if groups is not None and groups.shape != (len(X),):
        raise InputError(f"groups must be ({len(X)},), got {groups.shape}")
    cross_validate = groups is not None and len(np.unique(groups)) >= 2
    n_j, n_f = X.shape[1:]
    mean, scale, coef = np.zeros((n_j, n_f)), np.ones((n_j, n_f)), np.zeros((n_j, n_f, 3))
    chosen = np.full(n_j, np.nan)
    cv = {}
    for j in range(n_j):
        ok = np.isfinite(X[:, j]).all(axis=1) & np.isfinite(Y[:, j]).all(axis=1)
        if ok.sum() < 10 * n_f:
            raise InputError(f"joint {PAPER_JOINTS[j].name}: {int(ok.sum())} valid training samples, "
                             f"need ≥ {10 * n_f}")
        x, y = X[ok, j], Y[ok, j]
        mean[j], scale[j] = _standardise(x)
        if not cross_validate:
            chosen[j] = alpha
        else:
            g = groups[ok]
            held_out = {a: 0.0 for a in ALPHAS}
            uncorrected = float(np.mean(np.linalg.norm(y, axis=1)))
            for group in np.unique(g):
                train, test = g != group, g == group
                m, sd = _standardise(x[train])
                for a in ALPHAS:
                    w = _ridge((x[train] - m) / sd, y[train], a)
                    pred = (x[test] - m) / sd @ w
                    held_out[a] += np.linalg.norm(y[test] - pred, axis=1).sum() / ok.sum()
            best = min(held_out, key=held_out.get)
            cv[PAPER_JOINTS[j].child] = {"uncorrected_deg": round(float(np.degrees(uncorrected)), 3),
                                         "held_out_deg": round(float(np.degrees(held_out[best])), 3),
                                         "alpha": best}
            if held_out[best] < uncorrected:
                chosen[j] = best
        if np.isfinite(chosen[j]):
            coef[j] = _ridge((x - mean[j]) / scale[j], y, chosen[j])
    about = dict(trained_on or {})
    if cv:
        about["cross_validation"] = cv
    return CorrectionModel(mean, scale, coef, chosen, about)


def save_model(path: str | os.PathLike, model: CorrectionModel) -> Path:
    """Write the model file (module docstring)."""
    return atomic.write_npz(path, format=np.array(MODEL_FORMAT), version=np.array(MODEL_VERSION),
                            feature_names=np.array(model.feature_names), joints=np.array([j.child for j in PAPER_JOINTS]),
                            mean=model.mean.astype(np.float32), scale=model.scale.astype(np.float32),
                            coef=model.coef.astype(np.float32), alpha=np.asarray(model.alpha, dtype=np.float64),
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
        if (list(z["feature_names"]) not in (JOINT_FEATURES, JOINT_FEATURES + IR_FEATURES)
                or list(z["joints"]) != [j.child for j in PAPER_JOINTS]):
            raise FormatError("the model's features or joints differ from this software's", source=str(path))
        if z["mean"].shape != (len(PAPER_JOINTS), len(z["feature_names"])):
            raise FormatError(f"mean is {z['mean'].shape}, expected ({len(PAPER_JOINTS)}, {len(z['feature_names'])})",
                              source=str(path))
        return CorrectionModel(z["mean"].astype(np.float64), z["scale"].astype(np.float64),
                               z["coef"].astype(np.float64), z["alpha"].astype(np.float64), json.loads(str(z["trained_on"])))
