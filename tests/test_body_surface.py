"""The skinned body surface and IR ray casting (gtcapture.sim.body_surface)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.garment import load_garment
from gtcapture.body import JOINT_NAMES, BodyDimensions, body_pose_world, segment_bones_m
from gtcapture.errors import InputError
from gtcapture.sim.body_surface import GARMENT_OFFSET_M, PARTS, BodySurface, IrRayCaster, part_surface
from gtcapture.sim.programs import procedural_motion

DIMS = BodyDimensions(1.75)


@pytest.fixture(scope="module")
def surface():
    return BodySurface.build(DIMS)


def _rest(surface):
    return surface.rest_joint_world, np.broadcast_to(np.eye(3), (len(JOINT_NAMES), 3, 3))


def test_closed_manifold_of_a_human_size(surface):
    mesh = surface.posed(*_rest(surface))
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    assert surface.n_faces <= 20000
    lo, hi = mesh.bounds
    assert hi[1] == pytest.approx(DIMS.height_m, abs=0.01)  # crown (its hat)
    assert -0.01 < lo[1] < 0.03  # soles near the floor
    assert hi[0] - lo[0] > 1.6  # arm span at the T-pose
    # body volume ≈ 1 L/kg; a 1.75 m adult is 60–90 kg (plus loose garments)
    assert 0.055 < mesh.volume < 0.11


def test_skinning_weights_sum_to_one_and_rigid_motion_is_rigid(surface):
    assert np.allclose(surface.skin_weight.sum(axis=1), 1.0)
    p0, R0 = _rest(surface)
    assert np.allclose(surface.posed_vertices(p0, R0), surface.rest_vertices_world)
    R = Rotation.from_euler("yx", [70.0, 20.0], degrees=True).as_matrix()
    t = np.array([0.4, 0.1, -1.0])
    p = p0 @ R.T + t
    moved = surface.posed_vertices(p, np.broadcast_to(R, R0.shape))
    assert np.allclose(moved, surface.rest_vertices_world @ R.T + t, atol=1e-12)


def test_posed_mesh_stays_closed_and_follows_the_arm(surface):
    m = procedural_motion("upper-arms", dims=DIMS, tpose_error_deg=0.0)
    root, R_local = m.pose(np.array([4.5]))  # arm raised forward
    p, R = body_pose_world(DIMS, root, R_local)
    mesh = surface.posed(p[0], R[0])
    assert mesh.is_watertight
    hand = p[0, JOINT_NAMES.index("LHand")]
    assert np.min(np.linalg.norm(mesh.vertices - hand, axis=1)) < 0.05


def test_girth_scale_and_validation():
    thin = BodySurface.build(DIMS, girth_scale=0.9)
    wide = BodySurface.build(DIMS, girth_scale=1.2)
    v = [s.posed(*_rest(s)).volume for s in (thin, wide)]
    assert v[1] > 1.3 * v[0]
    with pytest.raises(InputError, match="girth_scale"):
        BodySurface.build(DIMS, girth_scale=3.0)


def test_ir_floor_distance_is_geometric(surface):
    garment = load_garment()
    ir = IrRayCaster(surface, garment, DIMS)
    p0, R0 = _rest(surface)
    mm = ir(np.zeros(1), R0[None], p0[None])[0]
    names = [s.name for s in garment.ir_sensors]
    k = names.index("left_foot")
    s = garment.ir_sensors[k]
    bone = segment_bones_m(DIMS)[s.segment]
    y = p0[JOINT_NAMES.index(s.segment), 1] + (s.along * bone + s.offset_m * s.normal_seg)[1]
    assert mm[k] == pytest.approx(1000.0 * y, abs=0.01)
    assert np.isnan(mm[names.index("left_hand")])  # T-pose: 1.4 m above the floor, beyond 200 mm


@pytest.mark.parametrize("height_m", [1.65, 1.739, 1.85])
@pytest.mark.parametrize("girth_scale", [0.9, 1.15])
def test_head_has_anthropometric_proportions(height_m, girth_scale):
    """The skin of the head (no hat): chin at 0.870 H, vertex at the stature (Winter, Biomechanics
    and Motor Control of Human Movement, 4th ed., Fig. 4.1); breadth ≈ 15.5 cm and length
    ≈ 19.5 cm (ANSUR II adult means; ±1.5 cm is about ±2.5 SD); the hat adds its offset on top."""
    head = next(p for p in PARTS if p.name == "head")
    dims = BodyDimensions(height_m)
    skin, *_ = part_surface(head, dims, girth_scale=girth_scale, garment_offset_scale=0.0)
    (x0, y0, z0), (x1, y1, z1) = skin.bounds
    assert y1 == pytest.approx(height_m, abs=0.002)
    assert (y1 - y0) / height_m == pytest.approx(1.0 - 0.870, abs=0.005)
    assert 0.14 < x1 - x0 < 0.17
    assert 0.18 < z1 - z0 < 0.21
    hat, *_ = part_surface(head, dims, girth_scale=girth_scale)
    assert hat.bounds[1, 1] - height_m == pytest.approx(GARMENT_OFFSET_M["hat"], abs=0.001)
    whole = BodySurface.build(dims, girth_scale=girth_scale)
    assert whole.rest_vertices_world[:, 1].max() == pytest.approx(hat.bounds[1, 1], abs=0.002)


def test_the_head_reaches_the_stature_whatever_the_torso():
    """With a torso shorter than Winter's fraction the vertex is lower than height_m: the skin's
    top is at BodyDimensions.stature_m(), which the fit's bench compares (not height_m)."""
    head = next(p for p in PARTS if p.name == "head")
    dims = BodyDimensions(1.739, {"torso": 0.972})
    skin, *_ = part_surface(head, dims, garment_offset_scale=0.0)
    assert skin.bounds[1, 1] == pytest.approx(dims.stature_m(), abs=0.002)
    assert dims.stature_m() == pytest.approx(1.739 - 0.23 * 0.028 * 1.739, abs=1e-9)
    assert BodyDimensions(1.739).stature_m() == pytest.approx(1.739, abs=1e-9)
