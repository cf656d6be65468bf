"""The tables stages hand each other inside a trial, each read and written here only.

- wearable/joint_angles.csv (fuse → evaluate): column t_s (trial clock, s), then for each of the
  paper's 12 joints, named by its child segment, the parent-to-child rotation as qx, qy, qz, qw
  (x,y,z,w) and as Z, X, Y Euler degrees (intrinsic ZXY, the BVH order; for reading by eye — the
  reader uses the quaternion).  Empty cells are NaN (joint not estimated).  One file per
  estimator (`gtcapture fuse --method`): joint_angles.csv is the paper's method, the others are
  joint_angles_<method>.csv in the same format (`joint_angles_path`).
- gt/confidence.csv (fit → evaluate): columns frame, t_host_s (the host time of every BVH frame of
  gt/skeleton.bvh), then the fit's per-frame figures (mean_residual_mm, inlier_fraction, n_points…).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gtcapture.body import PAPER_JOINTS
from gtcapture.errors import FormatError, InputError
from gtcapture.frames import euler_deg_from_quat_xyzw
from gtcapture.tables import read_csv_numeric, write_csv

JOINT_ANGLES_EULER_ORDER = "ZXY"  # intrinsic, as the BVH channels "Zrotation Xrotation Yrotation"
DEFAULT_METHOD = "paper"  # the estimator whose joint angles are wearable/joint_angles.csv


def joint_angles_path(wearable_dir: str | os.PathLike, method: str = DEFAULT_METHOD) -> Path:
    """The joint-angle table of one estimator in a trial's wearable/ directory:
    joint_angles.csv for the paper's method, joint_angles_<method>.csv for any other."""
    if not method.isidentifier():
        raise InputError(f"method name must be a plain identifier, got {method!r}")
    name = "joint_angles.csv" if method == DEFAULT_METHOD else f"joint_angles_{method}.csv"
    return Path(wearable_dir) / name


def joint_angle_methods(wearable_dir: str | os.PathLike, methods: Sequence[str]) -> list[str]:
    """Those of `methods` whose joint-angle table exists in wearable_dir, in the order given."""
    return [m for m in methods if joint_angles_path(wearable_dir, m).is_file()]


def _joint_angle_columns() -> tuple[list[str], list[list[str]]]:
    header, q_cols = ["t_s"], []
    for j in PAPER_JOINTS:
        q = [f"{j.child}_q{c}" for c in "xyzw"]
        q_cols.append(q)
        header += q + [f"{j.child}_{a.lower()}_deg" for a in JOINT_ANGLES_EULER_ORDER]
    return header, q_cols


def write_joint_angles_csv(path: str | os.PathLike, t_s: np.ndarray, q_parent_child_xyzw: np.ndarray, *,
                           overwrite: bool = True) -> Path:
    """Write t_s (N,) s and q_parent_child_xyzw (N, 12, 4) in PAPER_JOINTS order (NaN rows allowed)."""
    t_s = np.asarray(t_s, dtype=np.float64)
    q = np.asarray(q_parent_child_xyzw, dtype=np.float64)
    if q.shape != (len(t_s), len(PAPER_JOINTS), 4):
        raise InputError(f"q_parent_child_xyzw must be ({len(t_s)}, {len(PAPER_JOINTS)}, 4), got {q.shape}")
    euler_deg = euler_deg_from_quat_xyzw(q, JOINT_ANGLES_EULER_ORDER)
    table = np.concatenate([t_s[:, None], np.concatenate([q, euler_deg], axis=2).reshape(len(t_s), -1)], axis=1)
    header, _ = _joint_angle_columns()
    # time with nanosecond decimals (host clocks can be ~1e9 s); angles to 9 significant digits
    return write_csv(path, header, table, float_format=["{:.9f}"] + ["{:.9g}"] * (len(header) - 1),
                     overwrite=overwrite)


def read_joint_angles_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """wearable/joint_angles.csv → t_s (N,) s and q_parent_child_xyzw (N, 12, 4) (NaN where empty)."""
    header, q_cols = _joint_angle_columns()
    columns = read_csv_numeric(path, required=header, what="joint angles (run `gtcapture fuse` first)")
    t_s = columns["t_s"]
    if len(t_s) < 2 or not np.all(np.isfinite(t_s)) or np.any(np.diff(t_s) <= 0):
        raise FormatError("t_s must be ≥ 2 finite, strictly increasing times", source=str(path))
    return t_s, np.stack([np.stack([columns[c] for c in q], axis=-1) for q in q_cols], axis=1)


def write_confidence_csv(path: str | os.PathLike, t_host_s: np.ndarray, per_frame: dict[str, np.ndarray], *,
                         overwrite: bool = False) -> Path:
    """Write gt/confidence.csv: frame, t_host_s (F,) s exactly (repr), then each per-frame column (F,)."""
    t_host_s = np.asarray(t_host_s, dtype=np.float64)
    for name, values in per_frame.items():
        if np.shape(values) != t_host_s.shape:
            raise InputError(f"confidence column {name!r} has shape {np.shape(values)}, expected {t_host_s.shape}")
    header = ["frame", "t_host_s", *per_frame]
    rows = ([i, float(t), *(per_frame[c][i] for c in per_frame)] for i, t in enumerate(t_host_s))
    return write_csv(path, header, rows, float_format=["{}", "{!r}"] + ["{:.6g}"] * len(per_frame),
                     overwrite=overwrite)


def read_confidence_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """gt/confidence.csv → {column: (F,) float64}; t_host_s checked finite and strictly increasing."""
    columns = read_csv_numeric(path, required=("frame", "t_host_s"),
                               what="per-frame confidence of the fit (run `gtcapture fit`)")
    t = columns["t_host_s"]
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise FormatError("t_host_s must be finite and strictly increasing", source=str(path))
    return columns
