"""Which source joint drives each body-model joint: skeleton maps, matched by role.

A source skeleton is matched in two parts (docs/bvh.md):

- **limbs by name family**: the studios name limb joints differently and even contradict each
  other (CMU's and Mixamo's ``LeftShoulder`` is the clavicle, the anatomical CMU conversion's is
  the upper arm), so each family lists its names for clavicle, upper arm, forearm, hand, thigh,
  shin, foot and toe, with the common variants (``LeftToeBase`` / ``LeftToe`` / ``LeftToes``);
  names are compared without namespace prefix (``mixamorig:``) and case.
- **trunk by hierarchy**: the joints on the path from the hips to the head, whatever they are
  called (LowerBack, lowerback, Spine, Spine1, Spine2, Chest, Chest2, Neck, Neck1, lowerneck …):
  the chest is the joint the clavicles hang from, the lower and middle spine are the first and
  last links below it (the lower spine is the hips when there is only one link), the neck is
  the head's parent.

Joints the body model does not drive are optional: fingers (the hand's bone then ends at its
End Site, or the hand only takes its orientation), toes (the foot's bone ends at its End Site
and the toe turns with the foot), extra spine and neck links (skipped; retargeting swings each
bone onto the source bone, so what lies between is absorbed).

An unknown skeleton is mapped with a JSON file {body joint: source joint} (load_joint_map).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gtcapture.body import JOINT_NAMES
from gtcapture.errors import FormatError, InputError

END = ".end"  # suffix naming a joint's End Site as a bone end
LIMBS = ("Clavicle", "Shoulder", "Forearm", "Hand", "Thigh", "Shin", "Foot", "Toe")
LIMB_LANDMARKS = tuple(s + j for s in "LR" for j in ("Shoulder", "Forearm", "Hand", "Thigh", "Shin", "Foot", "Toe"))


@dataclass(frozen=True)
class SkeletonMap:
    """How one source skeleton maps onto the body model.

    kind : the name family matched ("cmu", "mixamo", …) or "custom".
    joints : {body joint: source joint} giving each body joint's orientation (and, by default,
        its bone ends).  tips : {body joint: source point or None} overriding the source end of
        a bone ("Name" or "Name.end"; None = no usable bone, orientation only).
    landmarks : body joints at the same anatomical point as their source joint (shoulders,
        elbows, wrists, hips, knees, ankles, balls of the feet) — where positions are compared.
    """

    kind: str
    joints: dict[str, str]
    tips: dict[str, str | None] = field(default_factory=dict)
    landmarks: tuple[str, ...] = ()


@dataclass(frozen=True)
class NameFamily:
    """A studio's limb names.  limbs : {limb role (LIMBS): name variants with "{L}" for the side
    word}; sides : the side words (left, right); hips, head : name variants; trunk_names : names
    typical of its trunk (only to label a skeleton that several families' limbs fit)."""

    kind: str
    limbs: dict[str, tuple[str, ...]]
    sides: tuple[str, str]
    hips: tuple[str, ...] = ("Hips", "Hip", "Pelvis")
    head: tuple[str, ...] = ("Head",)
    trunk_names: tuple[str, ...] = ()


_LEFT_ARM = {"Clavicle": ("{L}Shoulder",), "Shoulder": ("{L}Arm", "{L}UpArm"), "Forearm": ("{L}ForeArm",),
             "Hand": ("{L}Hand",), "Thigh": ("{L}UpLeg",), "Shin": ("{L}Leg",), "Foot": ("{L}Foot",),
             "Toe": ("{L}ToeBase", "{L}Toe", "{L}Toes")}
FAMILIES: dict[str, NameFamily] = {f.kind: f for f in (
    NameFamily("ipi", {r: ("{L}" + r,) for r in LIMBS}, ("L", "R"), trunk_names=("LowerSpine", "MiddleSpine")),
    # CMU, 31 joints (fairmotion's 01_01.bvh): LowerBack on Hips, Neck and Neck1 above Spine1
    NameFamily("cmu", _LEFT_ARM, ("Left", "Right"), trunk_names=("LowerBack", "Neck1")),
    # Mixamo: Spine, Spine1, Spine2; fingers and HeadTop_End as joints
    NameFamily("mixamo", _LEFT_ARM, ("Left", "Right"), trunk_names=("Spine2",)),
    # CMU converted with anatomical names (bvh11's 131_*.bvh)
    NameFamily("cmu_anatomical", {"Clavicle": ("{L}Collar",), "Shoulder": ("{L}Shoulder",),
                                  "Forearm": ("{L}Elbow",), "Hand": ("{L}Wrist",), "Thigh": ("{L}Hip",),
                                  "Shin": ("{L}Knee",), "Foot": ("{L}Ankle",), "Toe": ("{L}Toe", "{L}Toes")},
               ("Left", "Right"), trunk_names=("lowerback", "Chest2")),
    # Bandai Namco (22 joints): side as a suffix
    NameFamily("bandai_namco", {"Clavicle": ("Shoulder_{L}",), "Shoulder": ("UpperArm_{L}",),
                                "Forearm": ("LowerArm_{L}",), "Hand": ("Hand_{L}",), "Thigh": ("UpperLeg_{L}",),
                                "Shin": ("LowerLeg_{L}",), "Foot": ("Foot_{L}",), "Toe": ("Toes_{L}", "Toe_{L}")},
               ("L", "R")),
)}
OPTIONAL_LIMBS = ("Toe",)


def strip(name: str) -> str:
    """A joint name without namespace prefix ("mixamorig:Hips" → "Hips")."""
    return name.rsplit(":", 1)[-1]


class _Source:
    """Names and hierarchy of a source skeleton (names compared without prefix and case)."""

    def __init__(self, skeleton):
        self.names = [strip(n) for n in skeleton.names]
        self.parents = np.asarray(skeleton.parents)
        self.end_sites = skeleton.end_sites
        self.index = {n.lower(): i for i, n in enumerate(self.names)}

    def find(self, variants) -> int | None:
        for v in variants:
            if v.lower() in self.index:
                return self.index[v.lower()]
        return None

    def children(self, j: int) -> list[int]:
        return np.flatnonzero(self.parents == j).tolist()

    def path_up(self, j: int, to: int) -> list[int] | None:
        """Joints from `to` (exclusive) down to j (inclusive), or None if `to` is not an ancestor."""
        out = []
        while j != to:
            if j < 0:
                return None
            out.append(j)
            j = int(self.parents[j])
        return out[::-1]

    def has_end(self, j: int) -> bool:
        return j in self.end_sites and bool(np.linalg.norm(self.end_sites[j]) > 0)


def _limbs(src: _Source, fam: NameFamily) -> tuple[dict[str, int], list[str]]:
    """{body limb joint: source index} of a family's names, and the required ones missing."""
    found, missing = {}, []
    for body_side, word in zip("LR", fam.sides):
        for role, variants in fam.limbs.items():
            j = src.find([v.replace("{L}", word) for v in variants])
            if j is not None:
                found[body_side + role] = j
            elif role not in OPTIONAL_LIMBS:
                missing.append(variants[0].replace("{L}", word))
    return found, missing


def _tip(src: _Source, j: int, *, prefer: tuple[str, ...], descend: int) -> str | None:
    """The source end of the bone of a hand or head at joint j: a joint below it (of several
    children the first whose name holds a `prefer` word — the middle finger, the head top — and
    stop there; a single non-thumb child is followed up to `descend` levels: CMU's finger chain),
    else its End Site, else None (no usable bone)."""
    k = j
    for _ in range(descend):
        kids = [c for c in src.children(k) if "thumb" not in src.names[c].lower()]
        if len(kids) > 1:
            picked = [c for c in kids if any(w in src.names[c].lower() for w in prefer)]
            k = picked[0] if picked else k
            break
        if not kids:
            break
        k = kids[0]
    if k != j:
        return src.names[k]
    return src.names[j] + END if src.has_end(j) else None


def _match_family(src: _Source, fam: NameFamily) -> SkeletonMap | list[str]:
    """The family's map for this skeleton, or the names it misses."""
    limbs, missing = _limbs(src, fam)
    hips, head = src.find(fam.hips), src.find(fam.head)
    if hips is None:
        missing.insert(0, fam.hips[0])
    if head is None:
        missing.insert(0, fam.head[0])
    if missing:
        return missing
    trunk = src.path_up(head, hips)
    chest = int(src.parents[limbs["LClavicle"]])
    if trunk is None or chest not in trunk or int(src.parents[limbs["RClavicle"]]) != chest:
        return [f"a trunk from {src.names[hips]!r} to {src.names[head]!r} carrying both clavicles"]
    links = trunk[:trunk.index(chest)]  # between the hips and the chest
    neck = trunk[trunk.index(chest) + 1:-1]
    name = src.names
    spine = [hips] + links  # lower and middle spine: its first and last links (the hips if too few)
    joints = {"Hip": name[hips], "LowerSpine": name[spine[1] if len(spine) > 2 else hips],
              "MiddleSpine": name[spine[-1]],
              "Chest": name[chest], "Neck": name[neck[-1] if neck else chest], "Head": name[head]}
    tips: dict[str, str | None] = {}
    if not neck:  # no neck joint: the chest's bone runs to the head, the neck only turns
        tips["Chest"], tips["Neck"] = name[head], None
    if not links:  # the hips carry the chest: the lower spine only turns with the hips
        tips["LowerSpine"] = None
    tips["Head"] = _tip(src, head, prefer=("top", "end"), descend=1)
    for s in "LR":
        joints.update({s + r: name[limbs[s + r]] for r in LIMBS if s + r in limbs})
        tips[s + "Hand"] = _tip(src, limbs[s + "Hand"], prefer=("middle",), descend=2)
        if s + "Toe" not in limbs:  # no toe joint: the foot's bone ends at its End Site, the toe turns with it
            joints[s + "Toe"] = name[limbs[s + "Foot"]]
            foot = limbs[s + "Foot"]
            tips[s + "Foot"] = name[foot] + END if src.has_end(foot) else None
            tips[s + "Toe"] = None
    landmarks = tuple(j for j in (tuple(JOINT_NAMES) if fam.kind == "ipi" else LIMB_LANDMARKS)
                      if j in limbs or j not in LIMB_LANDMARKS)
    return SkeletonMap(fam.kind, joints, tips, landmarks)


def match_skeleton(skeleton) -> SkeletonMap:
    """The SkeletonMap of a gtcapture.bvh.BvhSkeleton by role (module docstring).

    When several families' names fit (CMU and Mixamo share their limb names), the one with more
    of its typical trunk names present labels the map.  Raises InputError naming the nearest
    family and what it misses when none fits.
    """
    src = _Source(skeleton)
    fits, missing = [], {}
    for fam in FAMILIES.values():
        got = _match_family(src, fam)
        if isinstance(got, SkeletonMap):
            fits.append((sum(src.find([n]) is not None for n in fam.trunk_names), got))
        else:
            missing[fam.kind] = got
    if fits:
        return max(fits, key=lambda f: f[0])[1]
    best = min(missing, key=lambda k: len(missing[k]))
    raise InputError(
        f"unknown skeleton: no joint map fits; nearest is {best!r}, missing {missing[best][:8]}; "
        "pass a joint map {body joint: source joint} (--joint-map FILE.json)"
    )


def custom_map(joint_map: dict, source: str = "joint_map") -> SkeletonMap:
    """A SkeletonMap from {body joint: source joint}: every body joint (JOINT_NAMES) named, each
    source joint a string; `source` names where the map came from in errors."""
    if not isinstance(joint_map, dict):
        raise InputError(f"a joint map is an object {{body joint: source joint}}, got {type(joint_map).__name__}",
                         source=source)
    missing = [j for j in JOINT_NAMES if j not in joint_map]
    unknown = sorted(set(joint_map) - set(JOINT_NAMES))
    if missing or unknown:
        raise InputError(f"joint_map lacks body joints {missing}" + (f" and names unknown ones {unknown}"
                                                                     if unknown else ""), source=source)
    bad = [k for k, v in joint_map.items() if not isinstance(v, str) or not v]
    if bad:
        raise InputError(f"joint_map entries {bad} must name a source joint (a string)", source=source)
    return SkeletonMap("custom", {j: joint_map[j] for j in JOINT_NAMES})


def load_joint_map(path: str | os.PathLike) -> SkeletonMap:
    """A custom SkeletonMap from a JSON file holding {body joint: source joint} (docs/bvh.md)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such joint map file", source=str(path))
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(f"not valid JSON ({e})", source=str(path)) from e
    return custom_map(doc, str(path))
