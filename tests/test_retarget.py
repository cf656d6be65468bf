"""Retargeting onto the body model: synthetic truth (the body model in disguise) and real mocap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.body import JOINT_NAMES, PARENT_INDEX, BodyDimensions, tpose_offsets
from gtcapture.bvh import Bvh, forward_kinematics, write_bvh
from gtcapture.bvh_parse import read_bvh
from gtcapture.errors import InputError
from gtcapture.retarget import body_bvh, fit_source, landmark_errors_m, retarget_to_body
from gtcapture.skeleton_maps import load_joint_map, match_skeleton

BVH_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh"
_J = len(JOINT_NAMES)


def _smooth_motion(rng, F=40, amplitude_rad=0.6, tpose_first=False):
    """Root path (F, 3) m and smooth random local rotations (F, J, 3, 3) of the body model."""
    t = np.linspace(0.0, 1.0, F)[:, None, None]
    rv = amplitude_rad * rng.normal(size=(1, _J, 3)) * np.sin(2 * np.pi * t + rng.uniform(0, 6, (1, _J, 3)))
    if tpose_first:
        rv = rv - rv[:1]
    R_local = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(F, _J, 3, 3)
    root = np.stack([np.linspace(0, 1.0, F), 0.95 + 0.02 * np.sin(6 * t[:, 0, 0]), np.zeros(F)], axis=1)
    return root, R_local


def test_body_model_bvh_round_trips_through_retargeting_as_identity(tmp_path, rng):
    dims = BodyDimensions(1.80)
    root, R_local = _smooth_motion(rng)
    path = write_bvh(tmp_path / "body.bvh", body_bvh(dims, root, R_local, 0.01))
    src = read_bvh(path)
    assert src.skeleton.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    res = retarget_to_body(src)
    assert (res.kind, res.reference, res.source_unit_m) == ("ipi", "rest", 1.0)
    assert res.dims.height_m == pytest.approx(1.80, abs=1e-9)
    assert all(v == pytest.approx(1.0, abs=1e-9) for v in res.dims.scale.values())
    np.testing.assert_allclose(res.root_position_m, root, atol=1e-9)
    np.testing.assert_allclose(res.R_local, R_local, atol=1e-7)
    assert res.frame_time_s == 0.01


def _disguise(dims, root, R_local, Q):
    """The same motion on a skeleton whose rest pose differs: joint j's frame is turned by Q[j]
    (offsets of its children and End Site become Q[j] o, its world rotation R_world Q[j]ᵀ), so
    every world position is unchanged.  Returns the source Bvh (iPi names)."""
    offsets, ends = tpose_offsets(dims)
    R_world = np.empty_like(R_local)
    for j, p in enumerate(PARENT_INDEX):
        R_world[:, j] = R_local[:, j] if p < 0 else R_world[:, p] @ R_local[:, j]
    S_world = R_world @ np.swapaxes(Q, -1, -2)[None]
    S_local = S_world.copy()
    S_local[:, 1:] = np.swapaxes(S_world[:, PARENT_INDEX[1:]], -1, -2) @ S_world[:, 1:]
    off = offsets.copy()
    for j, p in enumerate(PARENT_INDEX):
        if p >= 0:
            off[j] = Q[p] @ offsets[j]
    end_sites = {k: Q[JOINT_NAMES.index(k)] @ v for k, v in ends.items()}
    return Bvh.from_pose(JOINT_NAMES, PARENT_INDEX, off, end_sites, root, S_local, 0.02, euler_order="ZYX")


def test_an_arms_down_rest_pose_is_aligned_away(rng):
    # rest pose with the arms hanging (rotated about the forward axis, as CMU 131's are): the
    # rest alignment must recover the body-model motion exactly
    dims = BodyDimensions(1.70)
    root, R_local = _smooth_motion(rng)
    Q = np.broadcast_to(np.eye(3), (_J, 3, 3)).copy()
    for side, sign in (("L", -1), ("R", 1)):
        for seg in ("Shoulder", "Forearm", "Hand"):
            Q[JOINT_NAMES.index(side + seg)] = Rotation.from_euler("z", sign * 80, degrees=True).as_matrix()
    src = _disguise(dims, root, R_local, Q)
    res = retarget_to_body(src, source_unit_m=1.0)
    assert res.reference == "rest"
    np.testing.assert_allclose(res.R_local, R_local, atol=1e-7)
    np.testing.assert_allclose(res.root_position_m, root, atol=1e-9)


def test_a_meaningless_rest_pose_falls_back_to_frame_zero(rng):
    # every joint frame turned at random (like Bandai Namco's zero pose); frame 0 is the T-pose
    dims = BodyDimensions(1.70)
    root, R_local = _smooth_motion(rng, tpose_first=True)
    Q = Rotation.random(_J, random_state=rng).as_matrix()
    Q[0] = np.eye(3)
    src = _disguise(dims, root, R_local, Q)
    res = retarget_to_body(src, source_unit_m=1.0)
    assert res.reference == "frame 0"
    np.testing.assert_allclose(res.R_local, R_local, atol=1e-7)
    pos_body, _ = forward_kinematics(res.to_bvh())
    pos_src, _ = forward_kinematics(src)
    np.testing.assert_allclose(pos_body, pos_src, atol=1e-9)


def test_a_body_of_another_size_performs_the_source_scaled_to_it(rng):
    # the simulator retargets a clip onto its subject's dimensions: a body-model motion at 1.60 m
    # performed by a 1.80 m body of the same proportions keeps every joint's rotation and
    # scales the root's path (unscaled, the taller neck reached above the source's head and was
    # swung down onto it)
    root, R_local = _smooth_motion(rng)
    src = body_bvh(BodyDimensions(1.60), root, R_local, 0.02)
    res = retarget_to_body(src, dims=BodyDimensions(1.80), source_unit_m=1.0)
    assert res.source_scale == pytest.approx(1.80 / 1.60)
    np.testing.assert_allclose(res.R_local, R_local, atol=1e-7)
    np.testing.assert_allclose(res.root_position_m, root * 1.80 / 1.60, atol=1e-9)
    errors = landmark_errors_m(src, res, match_skeleton(src.skeleton))
    assert max(float(e.max()) for e in errors.values()) < 1e-6


def test_explicit_dims_and_errors():
    dims = BodyDimensions(1.75)
    root = np.zeros((2, 3))
    R_local = np.broadcast_to(np.eye(3), (2, _J, 3, 3))
    src = body_bvh(dims, root + [0, 0.9, 0], R_local, 0.1)
    res = retarget_to_body(src, dims=BodyDimensions(1.60))
    assert res.dims.height_m == 1.60
    with pytest.raises(InputError, match="reference_frame"):
        retarget_to_body(src, reference_frame=5)
    with pytest.raises(InputError, match="joint_map lacks"):
        retarget_to_body(src, joint_map={"Hip": "Hip"})


def _real(rel: str):
    path = BVH_DIR / rel
    if not path.exists():
        pytest.skip(f"shared BVH file {path} not found")
    return read_bvh(path)


@pytest.mark.parametrize(
    "rel, kind, reference, unit",
    [
        ("cmu/01_01.bvh", "cmu", "rest", "cmu"),
        ("cmu/131_03.bvh", "cmu_anatomical", "rest", "cmu"),
        ("cmu/scaled_131_01.bvh", "cmu_anatomical", "rest", "m"),
        ("bandai_namco/dataset-1_walk_normal_001.bvh", "bandai_namco", "frame 0", "cm"),
        ("bandai_namco/dataset-1_kick_normal_001.bvh", "bandai_namco", "frame 0", "cm"),
        ("format_examples/mixamo_skeleton.bvh", "mixamo", "rest", "cm"),
    ],
)
def test_real_mocap_retargets_within_a_few_cm(rel, kind, reference, unit):
    src = _real(rel)
    fit = fit_source(src)
    assert (fit.kind, fit.reference, fit.unit) == (kind, reference, unit)
    res = retarget_to_body(src)
    assert 1.4 <= res.dims.height_m <= 1.9
    err = np.stack(list(landmark_errors_m(src, res).values()), axis=1)  # (F, landmarks) m
    assert err.shape[1] == len(match_skeleton(src.skeleton).landmarks) == 14
    # Measured (docs/bvh.md): max 6.2 cm (CMU 01_01 left shoulder: CMU's clavicle starts at the
    # sternum, the body model's 9 cm higher), median ≤ 0.4 cm.
    assert np.median(err) < 0.01
    assert np.percentile(err, 95) < 0.025
    assert err.max() < 0.07
    # the retargeted body keeps the source's bone directions: R_local are rotations
    R = res.R_local
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)


def test_unknown_skeleton_is_refused():
    src = _real("format_examples/biovision_spec_example.bvh")
    with pytest.raises(InputError, match="joint-map"):
        match_skeleton(src.skeleton)


def test_a_custom_joint_map_retargets_renamed_joints(rng):
    from gtcapture.bvh import BvhSkeleton

    dims = BodyDimensions(1.75)
    root, R_local = _smooth_motion(rng, F=10)
    bvh = body_bvh(dims, root, R_local, 0.02)
    sk = bvh.skeleton
    renamed = Bvh(BvhSkeleton(tuple("ns:bone_" + n for n in sk.names), sk.parents, sk.offsets, sk.channels,
                              sk.end_sites), bvh.frame_time_s, bvh.motion)
    with pytest.raises(InputError, match="joint-map"):
        retarget_to_body(renamed)
    res = retarget_to_body(renamed, joint_map={j: "bone_" + j for j in JOINT_NAMES})
    assert res.kind == "custom"
    np.testing.assert_allclose(res.R_local, R_local, atol=1e-7)
    with pytest.raises(InputError, match="SkeletonMap"):
        landmark_errors_m(renamed, res)


def _drop_leaves(src: Bvh, names) -> Bvh:
    """src without the leaf joints `names` (dropped children first); a parent left without
    children gets the dropped joint's OFFSET as its End Site, as an exporter would write it."""
    from gtcapture.bvh import BvhSkeleton

    sk = src.skeleton
    drop = {sk.names.index(n) for n in names}
    ends = dict(sk.end_sites)
    for j in sorted(drop, reverse=True):
        assert not [c for c in range(sk.n_joints) if sk.parents[c] == j and c not in drop], sk.names[j]
        p = int(sk.parents[j])
        if p not in drop and not any(sk.parents[c] == p and c not in drop for c in range(sk.n_joints)):
            ends.setdefault(p, sk.offsets[j])
    keep = [j for j in range(sk.n_joints) if j not in drop]
    new = {j: i for i, j in enumerate(keep)}
    starts = sk.channel_starts()
    cols = [starts[j] + k for j in keep for k in range(len(sk.channels[j]))]
    skel = BvhSkeleton(tuple(sk.names[j] for j in keep), np.array([new.get(int(sk.parents[j]), -1) for j in keep]),
                       sk.offsets[keep], tuple(sk.channels[j] for j in keep),
                       {new[j]: v for j, v in ends.items() if j in new})
    return Bvh(skel, src.frame_time_s, src.motion[:, cols])


_CMU_FINGERS = ("LFingers", "LeftFingerBase", "LThumb", "RFingers", "RightFingerBase", "RThumb")


@pytest.mark.parametrize("drop, n_landmarks", [(_CMU_FINGERS, 14), (("LeftToeBase", "RightToeBase"), 12),
                                               (_CMU_FINGERS + ("LeftToeBase", "RightToeBase"), 12)])
def test_cmu_clips_without_fingers_or_toes_retarget_as_well(drop, n_landmarks):
    """Other studios' CMU exports: hands ending at the wrist, feet without toe joints."""
    full = _real("cmu/01_01.bvh")
    src = _drop_leaves(full, drop)
    assert src.skeleton.n_joints == full.skeleton.n_joints - len(drop)
    m = match_skeleton(src.skeleton)
    assert m.kind == "cmu" and len(m.landmarks) == n_landmarks
    res = retarget_to_body(src)
    err = np.stack(list(landmark_errors_m(src, res).values()), axis=1)
    assert np.median(err) < 0.01 and err.max() < 0.07
    # the limbs still follow the full skeleton's retargeting (toes aside: the toe turns with the foot)
    ref = retarget_to_body(full)
    p_ref, _ = forward_kinematics(ref.to_bvh())
    p_got, _ = forward_kinematics(res.to_bvh())
    body = [j for j, n in enumerate(JOINT_NAMES) if not n.endswith("Toe")]
    assert np.percentile(np.linalg.norm(p_got[:, body] - p_ref[:, body], axis=-1), 95) < 0.01


def test_a_trunk_named_otherwise_is_matched_by_the_hierarchy(rng):
    """CMU limb names on a trunk without LowerBack, Spine1 or Neck1: the body model in disguise."""
    from gtcapture.bvh import BvhSkeleton

    dims = BodyDimensions(1.72)
    root, R_local = _smooth_motion(rng, F=20)
    bvh = body_bvh(dims, root + [0, 0.9, 0], R_local, 0.02)
    rename = {"Hip": "Hips", "LowerSpine": "Spine", "MiddleSpine": "Back", "Chest": "UpperChest", "Neck": "Neck",
              "Head": "Head"}
    cmu = {"Clavicle": "Shoulder", "Shoulder": "Arm", "Forearm": "ForeArm", "Hand": "Hand", "Thigh": "UpLeg",
           "Shin": "Leg", "Foot": "Foot", "Toe": "ToeBase"}
    for s, word in (("L", "Left"), ("R", "Right")):
        rename.update({s + k: word + v for k, v in cmu.items()})
    sk = bvh.skeleton
    src = Bvh(BvhSkeleton(tuple(rename[n] for n in sk.names), sk.parents, sk.offsets, sk.channels, sk.end_sites),
              bvh.frame_time_s, bvh.motion)
    m = match_skeleton(src.skeleton)
    assert (m.joints["LowerSpine"], m.joints["MiddleSpine"], m.joints["Chest"]) == ("Spine", "Back", "UpperChest")
    res = retarget_to_body(src, source_unit_m=1.0)
    np.testing.assert_allclose(res.R_local, R_local, atol=1e-7)


def test_a_joint_map_file_maps_an_unknown_skeleton_and_bad_ones_are_refused(tmp_path, rng):
    import json

    from gtcapture.bvh import BvhSkeleton

    root, R_local = _smooth_motion(rng, F=10)
    bvh = body_bvh(BodyDimensions(1.75), root, R_local, 0.02)
    sk = bvh.skeleton
    src = Bvh(BvhSkeleton(tuple("b" + n for n in sk.names), sk.parents, sk.offsets, sk.channels, sk.end_sites),
              bvh.frame_time_s, bvh.motion)
    path = tmp_path / "map.json"
    path.write_text(json.dumps({j: "b" + j for j in JOINT_NAMES}))
    res = retarget_to_body(src, joint_map=load_joint_map(path))
    np.testing.assert_allclose(res.R_local, R_local, atol=1e-7)
    path.write_text(json.dumps({"Hip": "bHip"}))
    with pytest.raises(InputError, match="lacks body joints") as e:
        load_joint_map(path)
    assert str(path) in str(e.value)
    path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_joint_map(path)
    path.write_text(json.dumps({j: "nope" + j for j in JOINT_NAMES}))
    with pytest.raises(InputError, match="source has no joint"):
        retarget_to_body(src, joint_map=load_joint_map(path))
