import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.errors import InputError
from gtcapture.frames import (
    R_EARTH_BODY_TPOSE,
    R_ENU_NWU,
    apply_transform,
    canonical_quaternion,
    check_transform,
    invert_transform,
    make_transform,
    rotation_angle_rad,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)


def random_transforms(rng, n):
    return make_transform(Rotation.random(n, random_state=rng.integers(1 << 31)), rng.normal(size=(n, 3)))


def test_inverse_composes_to_identity(rng):
    T = random_transforms(rng, 50)
    np.testing.assert_allclose(T @ invert_transform(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(invert_transform(T), np.linalg.inv(T), atol=1e-12)


def test_apply_matches_homogeneous_product(rng):
    T = random_transforms(rng, 1)[0]
    p = rng.normal(size=(20, 3))
    homo = (T @ np.c_[p, np.ones(20)].T).T[:, :3]
    np.testing.assert_allclose(apply_transform(T, p), homo, atol=1e-12)


def test_chain_reads_left_to_right(rng):
    T_world_cam0, T_cam0_cam1 = random_transforms(rng, 2)
    p_cam1 = rng.normal(size=(5, 3))
    T_world_cam1 = T_world_cam0 @ T_cam0_cam1
    np.testing.assert_allclose(apply_transform(T_world_cam1, p_cam1),
                               apply_transform(T_world_cam0, apply_transform(T_cam0_cam1, p_cam1)), atol=1e-12)


def test_quaternion_order_round_trip_and_sign(rng):
    q = Rotation.random(30, random_state=1).as_quat()
    np.testing.assert_array_equal(wxyz_to_xyzw(xyzw_to_wxyz(q)), q)
    assert np.all(xyzw_to_wxyz(q)[:, 0] == q[:, 3])
    c = canonical_quaternion(-q)
    assert np.all(c[:, 3] >= 0)
    np.testing.assert_allclose(Rotation.from_quat(c).as_matrix(), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_rotation_angle(rng):
    angles = rng.uniform(0, np.pi, 20)
    R = Rotation.from_rotvec(angles[:, None] * np.array([0.0, 0.6, 0.8])).as_matrix()
    np.testing.assert_allclose(rotation_angle_rad(R), angles, atol=1e-7)


@pytest.mark.parametrize("bad, msg", [
    (np.eye(3), "shape"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
    (np.full((4, 4), np.nan), "NaN"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
])
def test_check_transform_rejects(bad, msg):
    with pytest.raises(InputError, match=msg):
        check_transform(bad, "T_world_cam0")


def test_earth_frames():
    # Body T-pose: left = west, up = up, forward = north (ENU).
    np.testing.assert_allclose(R_EARTH_BODY_TPOSE @ [1, 0, 0], [-1, 0, 0])
    np.testing.assert_allclose(R_EARTH_BODY_TPOSE @ [0, 0, 1], [0, 1, 0])
    assert np.isclose(np.linalg.det(R_EARTH_BODY_TPOSE), 1.0)
    # NWU north (x) is ENU y; NWU west (y) is ENU -x.
    np.testing.assert_allclose(R_ENU_NWU @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R_ENU_NWU @ [0, 1, 0], [-1, 0, 0], atol=1e-12)
