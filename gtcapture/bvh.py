"""BVH motion files: the data model, writing, and forward kinematics for all frames at once
(reading: gtcapture/bvh_parse.py).

Format (Biovision, as used by CMU, Bandai Namco, Mixamo, iPi; details and traps in docs/bvh.md):

- ``HIERARCHY`` then one or more ``ROOT name { ... }`` blocks; inside a joint block, ``OFFSET x y
  z`` (the joint's position in its parent's frame, file units), ``CHANNELS n <names>`` and
  nested ``JOINT name { ... }`` or ``End Site { OFFSET ... }`` blocks.  Names are the rest of
  the line, so they may hold spaces or colons (``mixamorig:Hips``).
- ``MOTION``, ``Frames: F``, ``Frame Time: dt`` (seconds), then F lines with one value per
  channel, joints in hierarchy order, each joint's channels in its own order.
- Channels are ``X/Y/Zposition`` (file units) and ``X/Y/Zrotation`` (degrees).  A joint's local
  rotation is the product of its rotation channels in the order listed:
  ``Zrotation Xrotation Yrotation`` means ``R = Rz(z) Rx(x) Ry(y)`` (intrinsic "ZXY" in scipy).
- Position channels, on any joint, REPLACE the matching OFFSET component (Bandai Namco files
  put 6 channels on every joint whose position values repeat the OFFSET); they are a
  translation in the parent's frame.
- World: ``R_world_j = R_world_parent R_local_j``, ``p_j = p_parent + R_world_parent t_j``.

bvhio is used in the tests as the independent reference for forward kinematics.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture import atomic
from gtcapture.errors import InputError

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
_AXIS = {"X": 0, "Y": 1, "Z": 2}


@dataclass(frozen=True, eq=False)
class BvhSkeleton:
    """A BVH hierarchy.

    names : tuple[str] (J,), joint names in file order (parents before children).
    parents : (J,) int64, parent index, -1 for a root.
    offsets : (J, 3) float64, OFFSET of each joint in its parent's frame, file units.
    channels : tuple of per-joint channel-name tuples, e.g. ("Zrotation", "Xrotation", "Yrotation").
    end_sites : {joint index: (3,) float64 End Site OFFSET in that joint's frame, file units}.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        names = tuple(str(n) for n in self.names)
        parents = np.asarray(self.parents, dtype=np.int64)
        offsets = np.asarray(self.offsets, dtype=np.float64)
        channels = tuple(tuple(str(c) for c in ch) for ch in self.channels)
        J = len(names)
        if parents.shape != (J,) or offsets.shape != (J, 3) or len(channels) != J:
            raise InputError(
                f"skeleton arrays disagree: {J} names, parents {parents.shape}, "
                f"offsets {offsets.shape}, {len(channels)} channel lists (expected (J,), (J, 3), J)"
            )
        if len(set(names)) != J:
            dup = sorted({n for n in names if names.count(n) > 1})
            raise InputError(f"duplicate joint names {dup}")
        for j, p in enumerate(parents):
            if not -1 <= p < j:
                raise InputError(f"joint {names[j]!r}: parent index {p} must be -1 or an earlier joint")
        for j, ch in enumerate(channels):
            for c in ch:
                if c not in POSITION_CHANNELS + ROTATION_CHANNELS:
                    raise InputError(f"joint {names[j]!r}: unknown channel {c!r}")
            if len(set(ch)) != len(ch):
                raise InputError(f"joint {names[j]!r}: repeated channel in {ch}")
        if not np.all(np.isfinite(offsets)):
            raise InputError("skeleton offsets contain NaN or infinite values")
        ends = {}
        for j, v in self.end_sites.items():
            v = np.asarray(v, dtype=np.float64)
            if not 0 <= int(j) < J or v.shape != (3,) or not np.all(np.isfinite(v)):
                raise InputError(f"end site {j}: expected a joint index < {J} and a finite (3,) offset")
            ends[int(j)] = v
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "end_sites", ends)

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def n_channels(self) -> int:
        return sum(len(ch) for ch in self.channels)

    def channel_starts(self) -> np.ndarray:
        """(J,) int64, column of each joint's first channel in the motion matrix."""
        sizes = np.array([len(ch) for ch in self.channels], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)

    def index(self, name: str) -> int:
        """Index of joint `name`; InputError listing the joints if absent."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"no joint {name!r} in skeleton; joints: {list(self.names)}") from None

    def rotation_order(self, j: int) -> str:
        """Rotation channel axes of joint j in file order, e.g. "ZXY" ("" if it has none)."""
        return "".join(c[0] for c in self.channels[j] if c in ROTATION_CHANNELS)


@dataclass(eq=False)
class Bvh:
    """A BVH motion: skeleton, frame time (s) and raw channel values.

    motion : (F, C) float64, one row per frame, columns in hierarchy/channel order; positions in
        file units, rotations in degrees.
    """

    skeleton: BvhSkeleton
    frame_time_s: float
    motion: np.ndarray

    def __post_init__(self):
        self.motion = np.asarray(self.motion, dtype=np.float64)
        C = self.skeleton.n_channels
        if self.motion.ndim != 2 or self.motion.shape[1] != C:
            raise InputError(f"motion must have shape (F, {C}) for this skeleton, got {self.motion.shape}")
        if not np.all(np.isfinite(self.motion)):
            raise InputError("motion contains NaN or infinite values")
        if not (np.isfinite(self.frame_time_s) and self.frame_time_s > 0):
            raise InputError(f"frame_time_s must be a positive number of seconds, got {self.frame_time_s}")
        self.frame_time_s = float(self.frame_time_s)

    @property
    def n_frames(self) -> int:
        return self.motion.shape[0]

    @property
    def frame_rate_hz(self) -> float:
        return 1.0 / self.frame_time_s

    def channel(self, j: int, name: str) -> np.ndarray | None:
        """(F,) values of channel `name` of joint j, or None if the joint lacks it."""
        ch = self.skeleton.channels[j]
        if name not in ch:
            return None
        return self.motion[:, self.skeleton.channel_starts()[j] + ch.index(name)]

    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3) float64, R_parent_joint: rotation channels multiplied in file order."""
        F, J = self.n_frames, self.skeleton.n_joints
        R = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        for j in range(J):
            order = self.skeleton.rotation_order(j)
            if not order:
                continue
            angles = np.stack([self.channel(j, a + "rotation") for a in order], axis=1)
            if len(set(order)) == len(order):
                # Uppercase = intrinsic: "ZXY" gives Rz @ Rx @ Ry, the BVH meaning.
                R[:, j] = Rotation.from_euler(order, angles, degrees=True).as_matrix()
            else:  # repeated axis (never seen in practice): compose channel by channel
                rot = Rotation.identity(F)
                for k, a in enumerate(order):
                    rot = rot * Rotation.from_euler(a, angles[:, k], degrees=True)
                R[:, j] = rot.as_matrix()
        return R

    def joint_translations(self) -> np.ndarray:
        """(F, J, 3) float64, file units: each joint's translation in its parent's frame — the
        OFFSET, with every component that has a position channel REPLACED by that channel."""
        t = np.broadcast_to(self.skeleton.offsets, (self.n_frames, self.skeleton.n_joints, 3)).copy()
        for j in range(self.skeleton.n_joints):
            for axis, name in enumerate(POSITION_CHANNELS):
                values = self.channel(j, name)
                if values is not None:
                    t[:, j, axis] = values
        return t

    @classmethod
    def from_pose(
        cls,
        names,
        parents,
        offsets,
        end_sites,
        root_position: np.ndarray,
        R_local: np.ndarray,
        frame_time_s: float,
        euler_order: str = "ZXY",
    ) -> "Bvh":
        """Build a Bvh from poses.

        names (J,), parents (J,) int (-1 root), offsets (J, 3) file units, end_sites
        {joint index or name: (3,)}; root_position (F, 3) file units (F, roots, 3 if several);
        R_local (F, J, 3, 3) R_parent_joint; frame_time_s seconds.  Roots get the 6 channels
        X/Y/Zposition + rotations in `euler_order`; other joints get the 3 rotations.
        """
        order = euler_order.upper()
        if sorted(order) != ["X", "Y", "Z"]:
            raise InputError(f"euler_order must be a permutation of XYZ, got {euler_order!r}")
        names = tuple(names)
        parents = np.asarray(parents, dtype=np.int64)
        ends = {(names.index(k) if isinstance(k, str) else int(k)): v for k, v in end_sites.items()}
        rot_ch = tuple(a + "rotation" for a in order)
        channels = tuple((POSITION_CHANNELS + rot_ch) if p < 0 else rot_ch for p in parents)
        skeleton = BvhSkeleton(names, parents, offsets, channels, ends)
        J = skeleton.n_joints
        R_local = np.asarray(R_local, dtype=np.float64)
        root_position = np.asarray(root_position, dtype=np.float64)
        if R_local.ndim != 4 or R_local.shape[1:] != (J, 3, 3):
            raise InputError(f"R_local must have shape (F, {J}, 3, 3), got {R_local.shape}")
        F = R_local.shape[0]
        if not np.all(np.isfinite(R_local)) or not np.allclose(
                np.swapaxes(R_local, -1, -2) @ R_local, np.eye(3), atol=1e-6) or np.any(np.linalg.det(R_local) < 0):
            raise InputError("R_local must hold finite rotation matrices (orthonormal, det +1)")
        n_roots = int(np.sum(parents < 0))
        if n_roots == 1 and root_position.shape == (F, 3):
            root_position = root_position[:, None]
        if root_position.shape != (F, n_roots, 3):
            raise InputError(f"root_position must have shape ({F}, 3) (or ({F}, roots, 3)), "
                             f"got {root_position.shape}")
        with warnings.catch_warnings():
            # At gimbal lock scipy sets the third angle to 0; the rotation is still exact.
            warnings.filterwarnings("ignore", message="Gimbal lock detected")
            euler = Rotation.from_matrix(R_local.reshape(-1, 3, 3)).as_euler(order, degrees=True)
        euler = euler.reshape(F, J, 3)
        columns = []
        r = 0
        for j in range(J):
            if parents[j] < 0:
                columns.append(root_position[:, r])
                r += 1
            columns.append(euler[:, j])
        return cls(skeleton, frame_time_s, np.concatenate(columns, axis=1))


def forward_kinematics(bvh: Bvh) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions and orientations for every frame at once.

    Returns positions (F, J, 3) float64 in file units and R_world_joint (F, J, 3, 3).
    """
    R_local = bvh.local_rotations()
    t = bvh.joint_translations()
    parents = bvh.skeleton.parents
    pos = np.empty_like(t)
    R_world = np.empty_like(R_local)
    for j, p in enumerate(parents):  # parents come first, so one pass over joints suffices
        if p < 0:
            pos[:, j] = t[:, j]
            R_world[:, j] = R_local[:, j]
        else:
            pos[:, j] = pos[:, p] + np.einsum("fab,fb->fa", R_world[:, p], t[:, j])
            R_world[:, j] = R_world[:, p] @ R_local[:, j]
    return pos, R_world


def end_site_positions(bvh: Bvh, positions: np.ndarray, R_world: np.ndarray) -> dict[int, np.ndarray]:
    """{joint index: (F, 3) world position of its End Site, file units} from forward_kinematics output."""
    return {
        j: positions[:, j] + np.einsum("fab,b->fa", R_world[:, j], off)
        for j, off in bvh.skeleton.end_sites.items()
    }


# Length units seen in BVH files, metres per file unit.  CMU's converted files keep the ASF
# "length 0.45" scale: one unit is 1/0.45 inch (CMU mocap FAQ), i.e. 0.0254 / 0.45 m.
UNITS_M: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,
}
_PLAUSIBLE_HEIGHT_M = (0.8, 2.6)  # joint extent of a standing adult (no head top: a bit short)
_TYPICAL_HEIGHT_M = 1.6


def vertical_extent(bvh: Bvh) -> float:
    """Standing-height estimate in file units: the extent along +y (BVH up) of all joints and
    End Sites, median over frames.  Lacks the head top when the file has no head End Site."""
    pos, R = forward_kinematics(bvh)
    ends = end_site_positions(bvh, pos, R)
    y = np.concatenate([pos[:, :, 1]] + [e[:, 1:2] for e in ends.values()], axis=1)
    return float(np.median(y.max(axis=1) - y.min(axis=1)))


def guess_unit(height: float) -> tuple[str, float]:
    """(unit name, metres per unit) for a body `height` in file units: the unit of UNITS_M that
    makes the height plausible (0.8–2.6 m), nearest to 1.6 m in ratio.  InputError if none does."""
    best = None
    for name, m in UNITS_M.items():
        h_m = height * m
        if _PLAUSIBLE_HEIGHT_M[0] <= h_m <= _PLAUSIBLE_HEIGHT_M[1]:
            score = abs(np.log(h_m / _TYPICAL_HEIGHT_M))
            if best is None or score < best[0]:
                best = (score, name, m)
    if best is None:
        raise InputError(f"body height {height:.4g} file units is implausible in any of {list(UNITS_M)}")
    return best[1], best[2]


# ---------------------------------------------------------------------------------------------
# Writing


def _num(v: float) -> str:
    # repr is the shortest string that parses back to the same float: exact round trip.
    return repr(float(v)) if v != 0 else "0"


def format_bvh(bvh: Bvh) -> str:
    """The BVH text of `bvh` (tabs, LF line ends), keeping names, order and channels."""
    sk = bvh.skeleton
    children: dict[int, list[int]] = {j: [] for j in range(sk.n_joints)}
    for j, p in enumerate(sk.parents):
        if p >= 0:
            children[int(p)].append(j)
    out = ["HIERARCHY"]

    def write_joint(j: int, depth: int):
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if sk.parents[j] < 0 else 'JOINT'} {sk.names[j]}")
        out.append(ind + "{")
        out.append(f"{ind}\tOFFSET " + " ".join(_num(v) for v in sk.offsets[j]))
        if sk.channels[j]:
            out.append(f"{ind}\tCHANNELS {len(sk.channels[j])} " + " ".join(sk.channels[j]))
        for c in children[j]:
            write_joint(c, depth + 1)
        if j in sk.end_sites:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET " + " ".join(_num(v) for v in sk.end_sites[j]))
            out.append(f"{ind}\t}}")
        out.append(ind + "}")

    order = [j for j in range(sk.n_joints) if sk.parents[j] < 0]
    for r in order:
        write_joint(r, 0)
    # Writing depth-first must reproduce the stored order, otherwise the motion columns would
    # no longer match the hierarchy.
    written = [ln.split(None, 1)[1] for ln in out if ln.lstrip().startswith(("ROOT ", "JOINT "))]
    if tuple(written) != sk.names:
        raise InputError("joint order is not depth-first (each joint's subtree contiguous); "
                         "BVH cannot store it")
    out.append("MOTION")
    out.append(f"Frames: {bvh.n_frames}")
    out.append(f"Frame Time: {_num(bvh.frame_time_s)}")
    out.extend(" ".join(_num(v) for v in row) for row in bvh.motion.tolist())
    return "\n".join(out) + "\n"


def write_bvh(path: str | os.PathLike, bvh: Bvh, *, overwrite: bool = False) -> Path:
    """Write `bvh` to `path` atomically; FileExistsError if it exists and not overwrite."""
    return atomic.write_text(path, format_bvh(bvh), overwrite=overwrite)
