"""Named poses of the skeleton fit v2 and the edits the tracker makes to a pose: the standing
poses a trial may start from, a standing pose placed at a cloud with a heading, and the limbs
swapped left for right.

Rotation vectors are of the body model at its T-pose (the subject facing +z, y up, the left arm
along +x); a left arm at the T-pose turns about the forward axis z (negative: down).  Elbow
flexion is the hinge angle of gtcapture.fit.joints (positive: the forearm swings forward).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture.fit.joints import FITTED_JOINTS

_NAMES = [j.name for j in FITTED_JOINTS]
_LEFT_RIGHT_ARMS = (("LShoulder", "RShoulder"), ("LForearm", "RForearm"))
_LEFT_RIGHT_LEGS = (("LThigh", "RThigh"), ("LShin", "RShin"), ("LFoot", "RFoot"))
_ELBOW_AXIS = {"LForearm": np.array([0.0, -1.0, 0.0]), "RForearm": np.array([0.0, 1.0, 0.0])}


def _arms(shoulder_down_deg: float, elbow_flexion_deg: float = 0.0) -> dict[str, tuple[float, float, float]]:
    """Both arms lowered by shoulder_down_deg from the T-pose, elbows flexed by elbow_flexion_deg."""
    down = np.radians(shoulder_down_deg)
    pose = {"LShoulder": (0.0, 0.0, -down), "RShoulder": (0.0, 0.0, down)}
    if elbow_flexion_deg:
        for name, axis in _ELBOW_AXIS.items():
            pose[name] = tuple(np.radians(elbow_flexion_deg) * axis)
    return pose


# (name, {joint: rotation vector}) of the standing poses a trial may start from: the held T-pose,
# arms down, the A-pose, and a guard stance (upper arms down, elbows flexed 120°: fists in front
# of the chest, as a boxer or a subject waiting with the hands raised)
START_POSES: tuple[tuple[str, dict[str, tuple[float, float, float]]], ...] = (
    ("T-pose", {}),
    ("arms down", _arms(80.0)),
    ("A-pose", _arms(45.0)),
    ("guard", _arms(70.0, 120.0)),
)


def standing_rotvecs(pose: dict[str, tuple[float, float, float]]) -> np.ndarray:
    """(K, 3) rotation vectors of FITTED_JOINTS for a pose {joint: rotation vector}, others zero."""
    rv = np.zeros((len(FITTED_JOINTS), 3))
    for k, name in enumerate(_NAMES):
        if name in pose:
            rv[k] = pose[name]
    return rv


def heading_rad(rotvec_hip: np.ndarray) -> float:
    """The heading (rotation about the vertical y, rad) of the body's forward axis +z under the
    root rotation rotvec_hip (3,)."""
    forward = Rotation.from_rotvec(rotvec_hip).apply([0.0, 0.0, 1.0])
    return float(np.arctan2(forward[0], forward[2]))


def placed_rotvec_layout(pose: dict[str, tuple[float, float, float]], root_m: np.ndarray, heading: float
                         ) -> np.ndarray:
    """Parameters in the rotvec layout (3 + 3K,): the standing pose with its root at root_m (3,)
    m, turned about the vertical by heading (rad)."""
    rv = standing_rotvecs(pose)
    rv[0] = (Rotation.from_rotvec([0.0, heading, 0.0]) * Rotation.from_rotvec(rv[0])).as_rotvec()
    return np.concatenate([np.asarray(root_m, float), rv.reshape(-1)])


def swapped_limbs(x_rotvec: np.ndarray, *, arms: bool = True, legs: bool = True) -> np.ndarray:
    """Parameters (3 + 3K,) in the rotvec layout with the left and right arms and/or legs
    exchanged, each mirrored through the body's sagittal plane (a rotation vector (x, y, z) of
    one side is (x, −y, −z) of the other)."""
    rv = np.asarray(x_rotvec, float)[3:].reshape(-1, 3).copy()
    pairs = (_LEFT_RIGHT_ARMS if arms else ()) + (_LEFT_RIGHT_LEGS if legs else ())
    mirror = np.array([1.0, -1.0, -1.0])
    for left, right in pairs:
        i, j = _NAMES.index(left), _NAMES.index(right)
        rv[i], rv[j] = rv[j] * mirror, rv[i] * mirror
    return np.concatenate([np.asarray(x_rotvec, float)[:3], rv.reshape(-1)])
