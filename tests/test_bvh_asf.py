"""CMU 01_01.bvh against the same take as Acclaim ASF/AMC (01.asf, 01_01.amc).

A minimal Acclaim reader lives here, test-only: it rebuilds world bone-end positions from the
ASF skeleton (bone direction, length, axis) and the AMC angles with the Acclaim rule
``L = C · M · C⁻¹`` (C from the bone's ``axis``, M from the frame's dofs, both x-then-y-then-z
static rotations, as in the CMU viewer), independently of BVH channel order and OFFSETs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.bvh import end_site_positions, forward_kinematics
from gtcapture.bvh_parse import read_bvh

CMU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh" / "cmu"
N_FRAMES = 400  # the AMC has 2752 frames; 400 keep the test quick and span jumps and a turn


def _read_asf(path: Path) -> dict:
    bones: dict[str, dict] = {}
    children: dict[str, list[str]] = {}
    section = None
    bone = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            section = line.split()[0]
            continue
        words = line.split()
        if section == ":bonedata":
            if words[0] == "begin":
                bone = {"dof": []}
            elif words[0] == "end":
                bones[bone["name"]] = bone
            elif words[0] == "name":
                bone["name"] = words[1]
            elif words[0] == "direction":
                bone["direction"] = np.array(words[1:4], dtype=float)
            elif words[0] == "length":
                bone["length"] = float(words[1])
            elif words[0] == "axis":
                assert words[4] == "XYZ"
                bone["axis"] = np.array(words[1:4], dtype=float)
            elif words[0] == "dof":
                bone["dof"] = words[1:]
        elif section == ":hierarchy" and words[0] not in ("begin", "end"):
            children[words[0]] = words[1:]
    return {"bones": bones, "children": children}


def _read_amc(path: Path, n_frames: int) -> dict[str, np.ndarray]:
    values: dict[str, list[list[float]]] = {}
    frame = 0
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ":")):
            continue
        if line.isdigit():
            frame = int(line)
            if frame > n_frames:
                break
            continue
        name, *nums = line.split()
        values.setdefault(name, []).append([float(v) for v in nums])
    return {k: np.array(v) for k, v in values.items()}


def _xyz(deg: np.ndarray) -> np.ndarray:
    """Static x, then y, then z: R = Rz Ry Rx (lowercase = extrinsic in scipy)."""
    return Rotation.from_euler("xyz", deg, degrees=True).as_matrix()


def _acclaim_positions(asf: dict, amc: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """{"root" or bone name: (F, 3)} world position of the root and of every bone's end."""
    root = amc["root"]
    F = len(root)
    pos = {"root": root[:, :3]}
    R = {"root": _xyz(root[:, 3:])}  # the root's axis is 0 0 0

    def walk(parent: str):
        for name in asf["children"].get(parent, []):
            b = asf["bones"][name]
            C = _xyz(b["axis"])
            angles = np.zeros((F, 3))
            for k, d in enumerate(b["dof"]):
                angles[:, "xyz".index(d[1])] = amc[name][:, k]
            M = _xyz(angles)
            R[name] = R[parent] @ C @ M @ C.T
            pos[name] = pos[parent] + b["length"] * (R[name] @ b["direction"])
            walk(name)

    walk("root")
    return pos


def test_cmu_bvh_matches_its_asf_amc():
    if not (CMU / "01.asf").exists():
        pytest.skip(f"CMU ASF/AMC files not found under {CMU}")
    asf = _read_asf(CMU / "01.asf")
    amc = _read_amc(CMU / "01_01.amc", N_FRAMES)
    ref = _acclaim_positions(asf, amc)

    bvh = read_bvh(CMU / "01_01.bvh")
    # The converter put a T-pose-like frame first (root at the take's start, every rotation
    # zero except thighs ±17° and arms ±5° about z): BVH frame k + 1 is AMC frame k.
    rotations = bvh.motion[0, 3:]
    assert np.count_nonzero(rotations) == 4 and sorted(np.abs(rotations[rotations != 0])) == [5, 5, 17, 17]
    bvh.motion = bvh.motion[1:N_FRAMES + 1]
    pos, R_world = forward_kinematics(bvh)
    ends = end_site_positions(bvh, pos, R_world)
    names = bvh.skeleton.names
    ours = {n: pos[:, j] for j, n in enumerate(names)}
    ours.update({names[j] + ".end": e for j, e in ends.items()})
    parent_of = {n: names[p] for n, p in zip(names, bvh.skeleton.parents) if p >= 0}
    parent_of.update({names[j] + ".end": names[j] for j in ends})
    body_size = float(np.ptp(ref["root"][:1] - np.array([ref[p][0] for p in ref]), axis=0).max())

    # Positions agree where the two skeletons are the same: root, legs, lower and upper back.
    for name, point in BVH_TO_ACCLAIM.items():
        if name in SAME_POSITION:
            err = np.linalg.norm(ours[name] - ref[point], axis=1).max()
            assert err < 1e-3 * body_size, f"{name} vs {point}: {err:.4g} units"
    # Every bone vector agrees, except where the conversion dropped an ASF bone that has
    # several children: the 2.06-unit thorax (the BVH's Neck and clavicles start at Spine1,
    # the upperback end) and the 1.74-unit wrists (FingerBase and Thumb sit on the Hand).
    dropped = {"Neck", "LeftShoulder", "RightShoulder", "LeftFingerBase", "RightFingerBase", "LThumb", "RThumb"}
    for name in dropped:
        assert not np.any(bvh.skeleton.offsets[names.index(name)])
    for name, point in BVH_TO_ACCLAIM.items():
        parent = parent_of.get(name)
        if parent is None or name in dropped:
            continue
        ours_vec = ours[name] - ours[parent]
        ref_vec = ref[point] - ref[BVH_TO_ACCLAIM[parent]]
        err = np.linalg.norm(ours_vec - ref_vec, axis=1).max()
        assert err < 1e-3 * body_size, f"bone {parent} → {name}: {err:.4g} units"


# BVH joint (or "<joint>.end" for its End Site) → the Acclaim point at the same place: BVH
# joints sit at the distal end of the ASF bone before them.
_SIDE = {
    "{S}HipJoint": "root", "{Side}UpLeg": "{s}hipjoint", "{Side}Leg": "{s}femur", "{Side}Foot": "{s}tibia",
    "{Side}ToeBase": "{s}foot", "{Side}ToeBase.end": "{s}toes",
    "{Side}Shoulder": "thorax", "{Side}Arm": "{s}clavicle", "{Side}ForeArm": "{s}humerus",
    "{Side}Hand": "{s}radius", "{Side}FingerBase": "{s}wrist", "{S}Fingers": "{s}hand",
    "{S}Fingers.end": "{s}fingers", "{S}Thumb": "{s}wrist", "{S}Thumb.end": "{s}thumb",
}
BVH_TO_ACCLAIM = {
    "Hips": "root", "LowerBack": "root", "Spine": "lowerback", "Spine1": "upperback", "Neck": "thorax",
    "Neck1": "lowerneck", "Head": "upperneck", "Head.end": "head",
    **{k.format(S=S, Side=Side): v.format(s=S.lower()) for S, Side in (("L", "Left"), ("R", "Right"))
       for k, v in _SIDE.items()},
}
SAME_POSITION = {n for n in BVH_TO_ACCLAIM if "Leg" in n or "Foot" in n or "Toe" in n or "HipJoint" in n} | {
    "Hips", "LowerBack", "Spine", "Spine1"}
