"""Retarget BVH motion from other skeletons (CMU, Bandai Namco, Mixamo, iPi) onto the body model.

Method (docs/bvh.md has the details):

1. Joint mapping (gtcapture/skeleton_maps.py): each body-model joint takes its orientation from
   one source joint, and its bone (the vector to its child, or to its chain end) corresponds to
   a source bone between two source points (joints or End Sites).  Limbs are matched by their
   studio's names, the trunk by the hierarchy; fingers, toes and extra spine links are optional.
2. Reference pose: the source's rest pose (all channels zero, OFFSETs) if it stands — trunk
   and leg bones within 50° of the body model's T-pose, in the source's own body frame (CMU
   01: a T-pose with the legs 20° apart; CMU 131: arms hanging; Mixamo: T-pose) — otherwise
   frame 0 of the motion (Bandai Namco's zero pose has every bone along its parent's x axis,
   not a human pose), taken as a neutral standing pose.
3. Rest alignment: at the reference pose, the body segment's world rotation A_j maps its T-pose
   bone direction onto the source bone direction exactly and its secondary axis (left for trunk
   and feet, forward for limbs) as near as possible onto the source's body-frame axis; the
   per-joint constant is C_j = R_world_src(ref)ᵀ A_j.
4. Every frame: R_world_body = R_world_src C_j, then the minimal rotation that takes its bone
   onto the source's bone of that frame (it corrects for unmapped source joints in between,
   e.g. CMU's Neck between Spine1 and Neck1).  Local rotations follow from the chain.
5. Dimensions: the body height (and, with ``fit_proportions``, the per-segment scales of
   BodyDimensions) are fitted to the source's bone lengths at the reference pose; lengths are
   converted to metres with the source unit (guessed from that height, or given).
   The root (Hip) is placed at the midpoint of the source's hip joints.  A body of other
   dimensions (``dims``, e.g. a simulated subject) performs the source scaled to its size: every
   source position, the root's path included, is scaled about the source's origin by the
   body's height over the source's (`RetargetResult.source_scale`) before the bones are swung
   towards it — unscaled, a taller body's neck reached above the source's head and was swung
   down onto it (CMU 131_03 onto a 1.74 m subject: the neck bent 120–150°, the head below it,
   the clavicles raised 30–60°).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture.body import END_SITES, JOINT_NAMES, PARENT_INDEX, BodyDimensions, tpose_offsets, tpose_positions
from gtcapture.bvh import POSITION_CHANNELS, UNITS_M, Bvh, end_site_positions, forward_kinematics, guess_unit
from gtcapture.errors import InputError
from gtcapture.skeleton_maps import END as _END
from gtcapture.skeleton_maps import SkeletonMap, custom_map, match_skeleton, strip

_J = len(JOINT_NAMES)


def _children(j: int) -> list[int]:
    return [c for c in range(_J) if PARENT_INDEX[c] == j]


def _body_bone(name: str) -> tuple[str, str]:
    """(from, to) of a body joint's bone: its only child, its End Site, or (Hip) right → left hip."""
    if name == "Hip":
        return "RThigh", "LThigh"
    kids = _children(JOINT_NAMES.index(name))
    if name in END_SITES:
        return name, name + _END
    if len(kids) == 1:
        return name, JOINT_NAMES[kids[0]]
    return name, "Neck"  # Chest: towards the neck; the clavicles branch off sideways


BODY_BONES: dict[str, tuple[str, str]] = {j: _body_bone(j) for j in JOINT_NAMES}
# Secondary axis of each segment in the T-pose (body frame: x left, y up, z forward) used to fix
# the twist at the reference pose: "forward" for limbs (it stays forward when a T-pose arm
# drops to the side about the forward axis), "left" for the trunk, head and feet, "up" for
# the pelvis whose bone already runs left.
_LIMBS = ("Clavicle", "Shoulder", "Forearm", "Hand", "Thigh", "Shin")
SECONDARY_AXIS: dict[str, np.ndarray] = {
    j: np.array([0.0, 1.0, 0.0]) if j == "Hip"
    else np.array([0.0, 0.0, 1.0]) if j[1:] in _LIMBS
    else np.array([1.0, 0.0, 0.0])
    for j in JOINT_NAMES
}


# A rest pose is usable as the reference when it stands: trunk and leg bones within 50° of the
# T-pose in the source's body frame (arms may hang or spread: both are neutral in twist).
_STANDING_CHECK = ("LowerSpine", "MiddleSpine", "Chest", "Neck", "LThigh", "LShin", "RThigh", "RShin")
_STANDING_MAX_DEG = 50.0


@dataclass(frozen=True)
class RetargetResult:
    """Body-model motion retargeted from a source BVH.

    root_position_m : (F, 3) world position of the Hip joint, metres (the source's world, +y up).
    R_local : (F, J, 3, 3) R_parent_joint in JOINT_NAMES order (the root's is R_world_Hip).
    dims : BodyDimensions used.  frame_time_s : seconds per frame (as the source file says).
    source_unit_m : metres per source file unit.  kind : detected skeleton map name.
    reference : "rest" or "frame <k>", the pose used for rest alignment.  source_scale : the
    factor the source's positions (metres) were scaled by to the body's size: the body's
    height over the source's fitted one (1 for the fitted dims).
    """

    root_position_m: np.ndarray
    R_local: np.ndarray
    dims: BodyDimensions
    frame_time_s: float
    source_unit_m: float
    kind: str
    reference: str
    source_scale: float = 1.0

    def to_bvh(self) -> Bvh:
        return body_bvh(self.dims, self.root_position_m, self.R_local, self.frame_time_s)


def body_bvh(dims: BodyDimensions, root_position_m: np.ndarray, R_local: np.ndarray,
             frame_time_s: float) -> Bvh:
    """The body model as a BVH in metres (iPi joint names, ZXY rotation channels).

    root_position_m (F, 3) metres; R_local (F, J, 3, 3) in JOINT_NAMES order; frame_time_s s.
    The root OFFSET is the T-pose hip height (its position channels replace it).
    """
    offsets, ends = tpose_offsets(dims)
    return Bvh.from_pose(JOINT_NAMES, PARENT_INDEX, offsets, ends, root_position_m, R_local,
                         frame_time_s, euler_order="ZXY")


# ---------------------------------------------------------------------------------------------


class _Resolved:
    """A SkeletonMap resolved to indices of one source skeleton."""

    def __init__(self, src: Bvh, m: SkeletonMap):
        index = {strip(n): i for i, n in enumerate(src.skeleton.names)}
        ends = src.skeleton.end_sites

        def point(p: str):
            if p.endswith(_END):
                j = index[p.removesuffix(_END)]
                return ("end", j) if j in ends and np.linalg.norm(ends[j]) > 0 else None
            return ("joint", index[p])

        def src_point(body_point: str):
            if body_point.endswith(_END):
                return point(m.joints[body_point.removesuffix(_END)] + _END)
            return point(m.joints[body_point])

        self.orient = np.array([index[m.joints[j]] for j in JOINT_NAMES])
        self.bone: list[tuple | None] = []
        for j in JOINT_NAMES:
            a, b = BODY_BONES[j]
            if j in m.tips:
                tip = m.tips[j]
                to = point(tip) if tip is not None else None
            else:
                to = src_point(b)
            frm = src_point(a)
            self.bone.append(None if to is None or frm is None else (frm, to))
        self.landmarks = [(JOINT_NAMES.index(j), index[m.joints[j]]) for j in m.landmarks]


def _points(pos: np.ndarray, ends: dict[int, np.ndarray], p: tuple) -> np.ndarray:
    kind, j = p
    return pos[:, j] if kind == "joint" else ends[j]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise InputError("zero-length bone: two mapped source points coincide")
    return v / n


def _min_rotation(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(F, 3, 3) smallest rotations taking unit vectors u (F, 3) onto v (F, 3)."""
    axis = np.cross(u, v)
    s = np.linalg.norm(axis, axis=-1)
    c = np.einsum("fi,fi->f", u, v)
    angle = np.arctan2(s, c)
    # antiparallel: any axis perpendicular to u will do
    perp = np.cross(u, np.where(np.abs(u[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    axis = np.where((s < 1e-9)[:, None], perp, axis)
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return Rotation.from_rotvec(axis * angle[:, None]).as_matrix()


def _rest_pose(src: Bvh) -> Bvh:
    """One frame with every channel zero except position channels, which take the OFFSET."""
    sk = src.skeleton
    row = np.zeros(sk.n_channels)
    for j, start in enumerate(sk.channel_starts()):
        for k, ch in enumerate(sk.channels[j]):
            if ch in POSITION_CHANNELS:
                row[start + k] = sk.offsets[j, POSITION_CHANNELS.index(ch)]
    return Bvh(sk, src.frame_time_s, row[None])


def _body_frame(pos, ends, res: _Resolved, f: int) -> np.ndarray:
    """(3, 3) columns left, up, forward of the source body at frame f of (pos, ends)."""
    L, R = (JOINT_NAMES.index(n) for n in ("LThigh", "RThigh"))
    LS, RS = (JOINT_NAMES.index(n) for n in ("LShoulder", "RShoulder"))
    p = {b: pos[f, res.orient[b]] for b in (L, R, LS, RS)}
    left = _unit(p[L] - p[R])
    up = 0.5 * (p[LS] + p[RS]) - 0.5 * (p[L] + p[R])
    up = _unit(up - left * np.dot(up, left))
    return np.stack([left, up, np.cross(left, up)], axis=1)


def _measures(positions: np.ndarray) -> dict[str, float]:
    """Lengths (same units as positions (J, 3) in JOINT_NAMES order) that BodyDimensions scales."""
    P = {n: positions[i] for i, n in enumerate(JOINT_NAMES)}

    def bone(a, b):
        return 0.5 * (np.linalg.norm(P["L" + a] - P["L" + b]) + np.linalg.norm(P["R" + a] - P["R" + b]))

    hips = 0.5 * (P["LThigh"] + P["RThigh"])
    shoulders = 0.5 * (P["LShoulder"] + P["RShoulder"])
    return {
        "arm": bone("Shoulder", "Forearm"), "forearm": bone("Forearm", "Hand"),
        "thigh": bone("Thigh", "Shin"), "shin": bone("Shin", "Foot"), "foot": bone("Foot", "Toe"),
        "hip_width": float(np.linalg.norm(P["LThigh"] - P["RThigh"])),
        "shoulder_width": float(np.linalg.norm(P["LShoulder"] - P["RShoulder"])),
        "torso": float(np.linalg.norm(shoulders - hips)),
    }


def fit_dimensions(src_measures: dict[str, float], *, fit_proportions: bool = True) -> tuple[float, dict[str, float]]:
    """Body height (source units) and per-segment scales matching `src_measures` (from _measures).

    Height: the stature chain thigh + shin + hip-to-shoulder, divided by the body model's
    fraction of height for it (the long, well-defined lengths every skeleton has); each scale
    then makes its (affine) body length equal the source's.
    """
    unit = _measures(tpose_positions(BodyDimensions(1.0)))  # fractions of height
    keys = [k for k in unit if k in src_measures]  # a length the source lacks keeps its default scale
    chain = ("thigh", "shin", "torso")
    height = float(sum(src_measures[k] for k in chain) / sum(unit[k] for k in chain))
    if not fit_proportions:
        return height, {}
    scales = {}
    for k in keys:
        at0 = _measures(tpose_positions(BodyDimensions(1.0, {k: 0.0})))[k]
        at1 = unit[k]
        scales[k] = float((src_measures[k] / height - at0) / (at1 - at0))
    return height, scales


def _body_dirs(d: BodyDimensions) -> list[np.ndarray]:
    """Unit T-pose bone direction of every body joint (JOINT_NAMES order)."""
    tp = tpose_positions(d)
    _, body_ends = tpose_offsets(d)
    out = []
    for j in JOINT_NAMES:
        a, b = BODY_BONES[j]
        pa = tp[JOINT_NAMES.index(a)]
        pb = tp[JOINT_NAMES.index(b.removesuffix(_END))]
        if b.endswith(_END):
            pb = pb + body_ends[b.removesuffix(_END)]
        out.append((pb - pa) / np.linalg.norm(pb - pa))
    return out


def _src_dirs(res: _Resolved, P, E, f: int) -> list[np.ndarray | None]:
    """Unit source bone direction at frame f for every body joint (None: no usable bone)."""
    return [None if bone is None else _unit(_points(P, E, bone[1])[f] - _points(P, E, bone[0])[f])
            for bone in res.bone]


def _resolve(src: Bvh, joint_map) -> tuple[SkeletonMap, _Resolved]:
    if joint_map is None:
        m = match_skeleton(src.skeleton)
    elif isinstance(joint_map, SkeletonMap):
        m = joint_map
    else:
        m = custom_map(joint_map)
    try:
        return m, _Resolved(src, m)
    except KeyError as e:
        raise InputError(f"joint map {m.kind!r}: source has no joint {e.args[0]!r}") from None


@dataclass(frozen=True)
class SourceFit:
    """What retargeting learns about a source skeleton.

    kind : skeleton map name.  reference : "rest" or "frame <k>".  height : stature estimate in
    file units.  scales : BodyDimensions scales fitted to the source's proportions.
    unit : guessed unit name (gtcapture.bvh.UNITS_M), or None if no unit makes it plausible.
    """

    kind: str
    reference: str
    height: float
    scales: dict[str, float]
    unit: str | None


class _Source:
    """Forward kinematics of the source motion and of its reference pose."""

    def __init__(self, src: Bvh, joint_map, reference_frame: int | None):
        self.map, self.res = _resolve(src, joint_map)
        self.pos, self.R_world = forward_kinematics(src)
        self.ends = end_site_positions(src, self.pos, self.R_world)
        if reference_frame is None:
            rest = _rest_pose(src)
            rest_pos, rest_R = forward_kinematics(rest)
            rest_ends = end_site_positions(rest, rest_pos, rest_R)
            B = _body_frame(rest_pos, rest_ends, self.res, 0)
            angles = [np.degrees(np.arccos(np.clip((B.T @ s) @ d, -1, 1)))
                      for name, s, d in zip(JOINT_NAMES, _src_dirs(self.res, rest_pos, rest_ends, 0),
                                            _body_dirs(BodyDimensions()))
                      if s is not None and name in _STANDING_CHECK]
            use_rest = max(angles) < _STANDING_MAX_DEG
        else:
            if not 0 <= reference_frame < src.n_frames:
                raise InputError(f"reference_frame {reference_frame} outside 0..{src.n_frames - 1}")
            use_rest = False
        if use_rest:
            self.ref = (rest_pos, rest_R, rest_ends, 0)
            self.reference = "rest"
        else:
            fr = reference_frame or 0
            self.ref = (self.pos, self.R_world, self.ends, fr)
            self.reference = f"frame {fr}"

    def fit(self, fit_proportions: bool = True) -> SourceFit:
        ref_pos, _, _, fr = self.ref
        # body joint positions ≈ their orientation joints (shoulders, hips, knees … coincide)
        at = np.array([ref_pos[fr, self.res.orient[j]] for j in range(_J)])
        measures = _measures(at)
        if any(self.res.orient[JOINT_NAMES.index(s + "Toe")] == self.res.orient[JOINT_NAMES.index(s + "Foot")]
               for s in "LR"):
            del measures["foot"]  # no toe joint: the foot keeps the body model's proportion
        height, scales = fit_dimensions(measures, fit_proportions=fit_proportions)
        try:
            unit = guess_unit(height)[0]
        except InputError:
            unit = None
        return SourceFit(self.map.kind, self.reference, height, scales, unit)


def fit_source(src: Bvh, *, joint_map: dict | SkeletonMap | None = None,
               reference_frame: int | None = None) -> SourceFit:
    """Detect the skeleton, choose the reference pose and fit height and proportions."""
    return _Source(src, joint_map, reference_frame).fit()


def retarget_to_body(
    src: Bvh,
    *,
    dims: BodyDimensions | None = None,
    joint_map: dict | SkeletonMap | None = None,
    source_unit_m: float | None = None,
    fit_proportions: bool = True,
    reference_frame: int | None = None,
) -> RetargetResult:
    """Retarget `src` onto the body model (see the module docstring for the method).

    dims : body dimensions to use; default: fitted to the source (height and, if
        fit_proportions, per-segment scales).  joint_map : a SkeletonMap or {body joint: source
        joint} for all JOINT_NAMES; default: detected from the names.  source_unit_m : metres per
        file unit; default guessed from the fitted height.  reference_frame : use this frame as
        the reference pose instead of the rest pose / frame 0 rule.
    """
    source = _Source(src, joint_map, reference_frame)
    fit = source.fit(fit_proportions)
    if source_unit_m is None:
        if fit.unit is None:
            raise InputError(f"cannot guess the unit of a body {fit.height:.4g} file units tall; "
                             "pass source_unit_m")
        source_unit_m = UNITS_M[fit.unit]
    if dims is None:
        dims = BodyDimensions(fit.height * source_unit_m, fit.scales)
    # metres of the body per source file unit: the source performed at the body's size
    to_body_m = dims.height_m / fit.height
    m, res, reference = source.map, source.res, source.reference
    pos, R_world, ends = source.pos, source.R_world, source.ends
    ref_pos, ref_R, ref_ends, fr = source.ref
    d_body = _body_dirs(dims)
    d_ref = _src_dirs(res, ref_pos, ref_ends, fr)
    B = _body_frame(ref_pos, ref_ends, res, fr)
    F = src.n_frames
    L, R = res.orient[JOINT_NAMES.index("LThigh")], res.orient[JOINT_NAMES.index("RThigh")]
    root_m = 0.5 * (pos[:, L] + pos[:, R]) * to_body_m
    offsets_m, _ = tpose_offsets(dims)
    R_body = np.empty((F, _J, 3, 3))
    p_body = np.empty((F, _J, 3))
    A_ref = np.empty((_J, 3, 3))
    for j, name in enumerate(JOINT_NAMES):  # parents first
        parent = PARENT_INDEX[j]
        p_body[:, j] = root_m if parent < 0 else p_body[:, parent] + R_body[:, parent] @ offsets_m[j]
        a = SECONDARY_AXIS[name]
        if d_ref[j] is None:  # no usable bone (zero-length End Site): rigid with the parent
            A = A_ref[parent] if parent >= 0 else B
        else:
            sec = B @ a
            if np.linalg.norm(np.cross(sec, d_ref[j])) < 0.2:  # nearly parallel: use the other axis
                a = np.cross(d_body[j], a)
                sec = B @ a
            A = Rotation.align_vectors([d_ref[j], sec], [d_body[j], a], weights=[np.inf, 1.0])[0].as_matrix()
        A_ref[j] = A
        R0 = R_world[:, res.orient[j]] @ (ref_R[fr, res.orient[j]].T @ A)
        bone = res.bone[j]
        if bone is not None:
            # Swing the bone onto the source: from this body joint towards the source point at
            # the bone's end (so differences in proportions do not accumulate down a chain);
            # the pelvis, whose bone runs hip to hip, onto the source's hip-to-hip direction.
            to = _points(pos, ends, bone[1]) * to_body_m
            start = p_body[:, j] if BODY_BONES[name][0] == name else _points(pos, ends, bone[0]) * to_body_m
            u = R0 @ d_body[j]
            v = to - start
            n = np.linalg.norm(v, axis=-1, keepdims=True)
            v = np.where(n > 1e-9, v / np.maximum(n, 1e-300), u)
            R0 = _min_rotation(u, v) @ R0
        R_body[:, j] = R0

    R_local = R_body.copy()
    par = PARENT_INDEX[1:]
    R_local[:, 1:] = np.swapaxes(R_body[:, par], -1, -2) @ R_body[:, 1:]
    return RetargetResult(root_m, R_local, dims, src.frame_time_s, float(source_unit_m), m.kind, reference,
                          to_body_m / float(source_unit_m))


def landmark_errors_m(src: Bvh, result: RetargetResult, joint_map: SkeletonMap | None = None
                      ) -> dict[str, np.ndarray]:
    """{body joint: (F,) metres} distance between retargeted body joints and the source joints
    at the same anatomical point (the map's landmarks), source in metres scaled to the body's
    size (result.source_unit_m · result.source_scale)."""
    if joint_map is None and result.kind == "custom":
        raise InputError("pass the SkeletonMap used for a 'custom' joint map (with its landmarks)")
    m = joint_map or match_skeleton(src.skeleton)
    res = _Resolved(src, m)
    pos_src, _ = forward_kinematics(src)
    pos_body, _ = forward_kinematics(result.to_bvh())
    to_body_m = result.source_unit_m * result.source_scale
    return {JOINT_NAMES[b]: np.linalg.norm(pos_body[:, b] - pos_src[:, s] * to_body_m, axis=-1)
            for b, s in res.landmarks}
