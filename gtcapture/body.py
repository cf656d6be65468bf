"""The body model: iPi Mocap Studio's BVH skeleton, its T-pose, and the paper's segments and joints.

The ground truth of the paper came from iPi Mocap Studio [25], so the skeleton uses its joint
names.  The rest pose is the T-pose with every joint frame aligned with the world (BVH: +y up,
the subject faces +z, its left is +x), so all joint rotations are zero in the calibration pose.

Dimensions scale from body height with the segment-length fractions of Drillis & Contini as
tabulated in D. A. Winter, *Biomechanics and Motor Control of Human Movement*, 4th ed., Fig. 4.1
(e.g. upper arm 0.186 H, forearm 0.146 H, hand 0.108 H, thigh 0.245 H, shank 0.246 H,
shoulder width 0.259 H, ankle height 0.039 H, foot length 0.152 H).  The spine split and the
hip-joint spacing are our choice, stated below.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gtcapture.errors import InputError

# (joint, parent); order is the BVH order (parents before children).
JOINT_PARENTS: tuple[tuple[str, str | None], ...] = (
    ("Hip", None),
    ("LowerSpine", "Hip"),
    ("MiddleSpine", "LowerSpine"),
    ("Chest", "MiddleSpine"),
    ("Neck", "Chest"),
    ("Head", "Neck"),
    ("LClavicle", "Chest"),
    ("LShoulder", "LClavicle"),
    ("LForearm", "LShoulder"),
    ("LHand", "LForearm"),
    ("RClavicle", "Chest"),
    ("RShoulder", "RClavicle"),
    ("RForearm", "RShoulder"),
    ("RHand", "RForearm"),
    ("LThigh", "Hip"),
    ("LShin", "LThigh"),
    ("LFoot", "LShin"),
    ("LToe", "LFoot"),
    ("RThigh", "Hip"),
    ("RShin", "RThigh"),
    ("RFoot", "RShin"),
    ("RToe", "RFoot"),
)
JOINT_NAMES: tuple[str, ...] = tuple(j for j, _ in JOINT_PARENTS)
PARENT_INDEX: np.ndarray = np.array(
    [-1 if p is None else JOINT_NAMES.index(p) for _, p in JOINT_PARENTS], dtype=np.int64
)
# Joints whose BVH "End Site" closes a chain: joint → end-site offset key.
END_SITES: tuple[str, ...] = ("Head", "LHand", "RHand", "LToe", "RToe")

# The paper's 13 tracked segments.  A segment's frame seg_<name> is the world frame of the BVH
# joint of the same name (the bone from that joint to its child), so at the T-pose every
# segment frame is aligned with the body frame.
SEGMENTS: tuple[str, ...] = (
    "Hip", "MiddleSpine", "Head",
    "LShoulder", "LForearm", "RShoulder", "RForearm",
    "LThigh", "LShin", "LFoot", "RThigh", "RShin", "RFoot",
)
SEGMENT_LABELS: dict[str, str] = {
    "Hip": "Pelvis", "MiddleSpine": "Torso", "Head": "Head",
    "LShoulder": "Left upper arm", "LForearm": "Left forearm",
    "RShoulder": "Right upper arm", "RForearm": "Right forearm",
    "LThigh": "Left thigh", "LShin": "Left shin", "LFoot": "Left foot",
    "RThigh": "Right thigh", "RShin": "Right shin", "RFoot": "Right foot",
}


@dataclass(frozen=True)
class PaperJoint:
    """One of the paper's 12 joint angles: R_{B'_j}^{B'_i}, child segment relative to parent segment."""

    name: str  # the paper's column name in Table III
    parent: str  # parent segment (a SEGMENTS entry)
    child: str  # child segment; also the BVH joint the angle is named after


# The paper's kinematic chain (Sec. IV-A): hip → middle spine → head, middle spine → shoulders
# → forearms, hip → thighs → shins → feet; order as in Table III.
PAPER_JOINTS: tuple[PaperJoint, ...] = (
    PaperJoint("Middle spine", "Hip", "MiddleSpine"),
    PaperJoint("Head", "MiddleSpine", "Head"),
    PaperJoint("Left shoulder", "MiddleSpine", "LShoulder"),
    PaperJoint("Left forearm", "LShoulder", "LForearm"),
    PaperJoint("Right shoulder", "MiddleSpine", "RShoulder"),
    PaperJoint("Right forearm", "RShoulder", "RForearm"),
    PaperJoint("Left thigh", "Hip", "LThigh"),
    PaperJoint("Left shin", "LThigh", "LShin"),
    PaperJoint("Left foot", "LShin", "LFoot"),
    PaperJoint("Right thigh", "Hip", "RThigh"),
    PaperJoint("Right shin", "RThigh", "RShin"),
    PaperJoint("Right foot", "RShin", "RFoot"),
)


@dataclass(frozen=True)
class BodyDimensions:
    """Per-subject body dimensions.

    height_m : the height, metres, whose Winter fractions the lengths are: the standing
        height when the torso's scale is 1 (in general `stature_m()`).
    scale : optional per-length multipliers on the Winter fractions, keyed by
        "arm", "forearm", "thigh", "shin", "shoulder_width", "hip_width", "torso", "foot".
    """

    height_m: float = 1.75
    scale: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        if not 1.0 <= self.height_m <= 2.5:
            raise InputError(f"body height must be 1.0–2.5 m (metres, not cm), got {self.height_m}")
        unknown = set(self.scale) - set(_SCALE_KEYS)
        if unknown:
            raise InputError(f"unknown body scale keys {sorted(unknown)}; known: {list(_SCALE_KEYS)}")

    def length_m(self, key: str) -> float:
        return _FRACTIONS[key] * self.height_m * self.scale.get(_SCALE_OF.get(key, key), 1.0)

    def stature_m(self) -> float:
        """Standing height, metres: the vertex (the Head's end site) above the floor in the
        T-pose — hip height, the three torso segments (scaled by "torso"), neck, head, head top."""
        return sum(self.length_m(k) for k in ("hip_height", *_TORSO, "neck", "head", "head_top"))


# Fractions of height (Winter Fig. 4.1, Drillis & Contini), and our spine/hip split:
_FRACTIONS = {
    "hip_height": 0.530,  # greater trochanter ≈ hip-joint height
    "lower_spine": 0.040, "middle_spine": 0.080, "chest": 0.110,  # our split, hip 0.53 H → chest 0.76 H
    "neck": 0.070, "head": 0.070, "head_top": 0.100,  # C7 0.83 H, skull base 0.90 H
    "clavicle_lateral": 0.030, "clavicle_up": 0.058,  # shoulder joints at 0.818 H
    "shoulder_half_width": 0.1295,  # 0.259 H between shoulder joints
    "arm": 0.186, "forearm": 0.146, "hand": 0.108,
    "hip_half_width": 0.050,  # our choice: hip joints 0.10 H apart (≈ 0.53 × pelvis width 0.191 H)
    "thigh": 0.245, "shin": 0.246, "ankle_height": 0.039,
    "foot_forward": 0.110, "toe": 0.040,
}
_SCALE_OF = {
    "shoulder_half_width": "shoulder_width", "hip_half_width": "hip_width",
    "lower_spine": "torso", "middle_spine": "torso", "chest": "torso",
    "foot_forward": "foot", "toe": "foot", "ankle_height": "foot",
}
_SCALE_KEYS = ("arm", "forearm", "thigh", "shin", "shoulder_width", "hip_width", "torso", "foot")
_TORSO = ("lower_spine", "middle_spine", "chest")


def tpose_offsets(dims: BodyDimensions = BodyDimensions()) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """T-pose joint offsets from each joint's parent, metres, world-aligned frames.

    Returns offsets_m (J, 3) in JOINT_NAMES order (the root's is its position above the floor
    origin) and end_sites_m {joint: (3,)} for the chain ends in END_SITES.
    """
    L = dims.length_m
    off = {
        "Hip": (0.0, L("hip_height"), 0.0),
        "LowerSpine": (0.0, L("lower_spine"), 0.0),
        "MiddleSpine": (0.0, L("middle_spine"), 0.0),
        "Chest": (0.0, L("chest"), 0.0),
        "Neck": (0.0, L("neck"), 0.0),
        "Head": (0.0, L("head"), 0.0),
        "LThigh": (L("hip_half_width"), 0.0, 0.0),
        "LShin": (0.0, -L("thigh"), 0.0),
        "LFoot": (0.0, -L("shin"), 0.0),
        "LToe": (0.0, -0.75 * L("ankle_height"), L("foot_forward")),  # ball of the foot
    }
    clav_x = L("clavicle_lateral")
    off["LClavicle"] = (clav_x, L("clavicle_up"), 0.0)
    off["LShoulder"] = (L("shoulder_half_width") - clav_x, 0.0, 0.0)
    off["LForearm"] = (L("arm"), 0.0, 0.0)
    off["LHand"] = (L("forearm"), 0.0, 0.0)
    for left in ("LClavicle", "LShoulder", "LForearm", "LHand", "LThigh", "LShin", "LFoot", "LToe"):
        x, y, z = off[left]
        off["R" + left[1:]] = (-x, y, z)
    offsets = np.array([off[j] for j in JOINT_NAMES], dtype=np.float64)
    ends = {
        "Head": np.array([0.0, L("head_top"), 0.0]),
        "LHand": np.array([L("hand"), 0.0, 0.0]),
        "RHand": np.array([-L("hand"), 0.0, 0.0]),
        "LToe": np.array([0.0, -0.25 * L("ankle_height"), L("toe")]),
        "RToe": np.array([0.0, -0.25 * L("ankle_height"), L("toe")]),
    }
    return offsets, ends


def tpose_positions(dims: BodyDimensions = BodyDimensions()) -> np.ndarray:
    """(J, 3) world joint positions, metres, of the T-pose (root over the origin, feet on y = 0)."""
    offsets, _ = tpose_offsets(dims)
    pos = np.zeros_like(offsets)
    for j, p in enumerate(PARENT_INDEX):
        pos[j] = offsets[j] if p < 0 else pos[p] + offsets[j]
    return pos


def segment_index(name: str) -> int:
    """Index of a BVH joint / segment name in JOINT_NAMES; InputError for an unknown name."""
    try:
        return JOINT_NAMES.index(name)
    except ValueError:
        raise InputError(f"unknown joint {name!r}; the body model has {list(JOINT_NAMES)}") from None


def paper_joint_rotations(R_world_joint: np.ndarray, joint_names: tuple[str, ...] = JOINT_NAMES) -> np.ndarray:
    """The paper's 12 joint angles from world joint orientations (forward kinematics of a BVH).

    R_world_joint : (F, J, 3, 3) world orientation of every joint (= segment frame seg_<joint>).
    joint_names : the J names in that array's order (must include every SEGMENTS name).
    Returns R_parent_child (F, 12, 3, 3) in PAPER_JOINTS order: R_world_parentᵀ R_world_child.
    """
    missing = [s for s in SEGMENTS if s not in joint_names]
    if missing:
        raise InputError(f"skeleton lacks the tracked segments {missing}; expected the body model's joint names")
    index = {n: i for i, n in enumerate(joint_names)}
    parent = R_world_joint[:, [index[j.parent] for j in PAPER_JOINTS]]
    child = R_world_joint[:, [index[j.child] for j in PAPER_JOINTS]]
    return np.swapaxes(parent, -1, -2) @ child


def segment_bones_m(dims: BodyDimensions = BodyDimensions()) -> dict[str, np.ndarray]:
    """T-pose bone vector (3,) metres of every body-model segment: its first child's offset, or its end site."""
    offsets, ends = tpose_offsets(dims)
    bones = {}
    for j, name in enumerate(JOINT_NAMES):
        children = np.flatnonzero(PARENT_INDEX == j)
        bones[name] = ends[name] if name in ends else offsets[children[0]]
    return bones


def body_pose_world(dims: BodyDimensions, root_position_m: np.ndarray, R_local: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of the body model, vectorised over frames.

    root_position_m : (N, 3) world metres; R_local : (N, J, 3, 3).
    Returns p_world_joint (N, J, 3) metres and R_world_joint (N, J, 3, 3).
    """
    offsets, _ = tpose_offsets(dims)
    n = len(root_position_m)
    p = np.empty((n, len(JOINT_NAMES), 3))
    R = np.empty((n, len(JOINT_NAMES), 3, 3))
    for j, par in enumerate(PARENT_INDEX):
        if par < 0:
            p[:, j] = root_position_m
            R[:, j] = R_local[:, j]
        else:
            p[:, j] = p[:, par] + R[:, par] @ offsets[j]
            R[:, j] = R[:, par] @ R_local[:, j]
    return p, R


def is_descendant(joint: int, ancestor: int) -> bool:
    """Whether body-model joint index `joint` is `ancestor` or lies below it in the hierarchy."""
    while joint >= 0:
        if joint == ancestor:
            return True
        joint = int(PARENT_INDEX[joint])
    return False
