"""The fitted joints of the skeleton fit v2: which are hinges, which are balls, and the soft
range of motion of each.

Elbows and knees are hinges (flexion only; the forearm's pronation is held at the T-pose's, as
the paper did not track it).  At the T-pose (palms down, the subject facing +z) elbow flexion
swings the forearm forward: the left elbow turns about −y of the upper arm, the right about +y;
knee flexion swings the shin backward, about +x of the thigh.  Every other fitted joint is a
ball (a rotation vector).

Soft ranges of motion, in degrees, from the normal values of the American Academy of
Orthopaedic Surgeons, *Joint Motion: Method of Measuring and Recording* (1965), as tabulated in
C. C. Norkin & D. J. White, *Measurement of Joint Motion*, 4th ed. (2009), Appendix A: elbow
flexion 0–150°, knee flexion 0–135°; for the balls, the largest single-plane excursion of the
joint bounds the rotation angle |θ|: shoulder 180° (flexion / abduction), hip 120° (flexion),
ankle 50° (plantar flexion), cervical spine 80° (rotation), thoracolumbar spine 80° (flexion).
Hinges may over-extend by HYPEREXTENSION_DEG (measurement noise on a straight limb).  The
limits are soft: a quadratic penalty beyond them, not a hard bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HYPEREXTENSION_DEG = 5.0


@dataclass(frozen=True)
class FittedJoint:
    """One fitted joint: name (a body-model joint); hinge_axis (3,) unit axis in the parent's
    frame for a hinge, None for a ball; the soft range lo_deg…hi_deg of the hinge angle, or
    0…hi_deg of a ball's rotation angle."""

    name: str
    hinge_axis: tuple[float, float, float] | None
    lo_deg: float
    hi_deg: float

    @property
    def n_dof(self) -> int:
        return 1 if self.hinge_axis is not None else 3


def _hinge(name: str, axis, hi_deg: float) -> FittedJoint:
    return FittedJoint(name, tuple(float(v) for v in axis), -HYPEREXTENSION_DEG, hi_deg)


def _ball(name: str, hi_deg: float) -> FittedJoint:
    return FittedJoint(name, None, 0.0, hi_deg)


# Order as gtcapture.fit.skeleton.FREE_JOINTS (the root "Hip" first: its rotation is the body's
# heading and tilt, unlimited).
FITTED_JOINTS: tuple[FittedJoint, ...] = (
    _ball("Hip", 360.0),
    _ball("MiddleSpine", 80.0),
    _ball("Head", 80.0),
    _ball("LShoulder", 180.0),
    _hinge("LForearm", (0.0, -1.0, 0.0), 150.0),
    _ball("RShoulder", 180.0),
    _hinge("RForearm", (0.0, 1.0, 0.0), 150.0),
    _ball("LThigh", 120.0),
    _hinge("LShin", (1.0, 0.0, 0.0), 135.0),
    _ball("LFoot", 50.0),
    _ball("RThigh", 120.0),
    _hinge("RShin", (1.0, 0.0, 0.0), 135.0),
    _ball("RFoot", 50.0),
)


def all_balls() -> tuple[FittedJoint, ...]:
    """The same joints with every hinge a ball (3 DOF, unlimited): the v1 fitter's joints."""
    return tuple(_ball(j.name, 360.0) for j in FITTED_JOINTS)


def parameters_from_rotvecs(joints: tuple[FittedJoint, ...], rotvecs: np.ndarray) -> np.ndarray:
    """Parameters (Σ n_dof,) of the joints from their rotation vectors (K, 3); a hinge keeps the projection of its rotation vector
    on its axis (the nearest hinge rotation for small off-axis parts)."""
    parts = [rv if j.hinge_axis is None else [float(np.dot(rv, j.hinge_axis))] for j, rv in zip(joints, rotvecs)]
    return np.concatenate([np.asarray(p, float) for p in parts])
