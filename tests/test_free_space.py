"""The free-space term of skeleton fit v2 (gtcapture.fit.free_space): its analytic gradient and
Gauss–Newton matrix against finite differences, the views of the loader, and a sparsely seen
arm held inside the silhouettes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.fit.articulated import ArticulatedFitter
from gtcapture.fit.free_space import (
    FREE_MARGIN_M,
    MIN_HEIGHT_M,
    NO_RETURN_OPEN_PX,
    VIEW_STEP,
    capsule_surface_samples,
    free_space_normal_equations,
    free_space_view,
)
from gtcapture.fit.joints import FITTED_JOINTS
from gtcapture.fit.skeleton import CAPSULES
from tests.synthetic import BODY_DIMS as DIMS
from tests.synthetic import JOINT_INDEX as IDX
from tests.synthetic import person_segmenter

_NAMES = [j.name for j in FITTED_JOINTS]
_LEFT_ARM = [i for i, c in enumerate(CAPSULES) if c.bone in ("LShoulder", "LForearm", "LHand")]


@pytest.fixture(scope="module")
def scene(rendered):
    """The last rendered frame: its points, views, the fitter and the fit of all its points,
    tracked from the T-pose of the first frame through the arms' lowering as the tracker does (a
    fit of the last frame from the T-pose alone takes a wrong minimum: left elbow 7.8 cm off)."""
    cameras, empty, depth, p_true = rendered
    segmenter = person_segmenter(cameras, empty)
    fitter = ArticulatedFitter(DIMS)
    x = np.zeros(fitter.n_params)
    x[:3] = p_true[0, 0]
    rng = np.random.default_rng(0)
    for frame in depth:
        points, _, views = segmenter.foreground_and_views(frame)
        x = fitter.fit_frame(points[rng.choice(len(points), 1200, replace=False)], x, iterations=40).x
    return points, views, fitter, x, p_true[-1]


@pytest.fixture(scope="module")
def readings_only_views(rendered):
    """The last rendered frame's views with only readings behind the background as free space
    (the room's no-return pixels left unobserved, as before they counted)."""
    cameras, empty, depth, _ = rendered
    segmenter = person_segmenter(cameras, empty)
    out = []
    for cam, camera in cameras.items():
        _, z, mask = segmenter._camera(cam, depth[-1][cam])
        intr = camera.intrinsics
        out.append(free_space_view(z, mask, intr.fx, intr.fy, intr.cx, intr.cy, segmenter.stride,
                                   camera.T_world_cam))
    return tuple(out)


def _raise_left_arm(fitter, x, angle_rad):
    x = x.copy()
    i = 3 + fitter._dof_start[_NAMES.index("LShoulder")]
    x[i:i + 3] = (Rotation.from_rotvec([0.0, 0.0, angle_rad]) * Rotation.from_rotvec(x[i:i + 3])).as_rotvec()
    return x


def test_samples_lie_on_the_capsule_surfaces(rng):
    a = rng.normal(0.0, 1.0, (4, 3))
    b = a + rng.normal(0.0, 0.3, (4, 3))
    r0, r1 = rng.uniform(0.02, 0.06, 4), rng.uniform(0.02, 0.06, 4)
    samples, owner = capsule_surface_samples(a, b, r0, r1)
    from gtcapture.fit.capsule_kernel import signed_distances
    d, _ = signed_distances(samples, a, b, r0, r1)
    # on its own capsule's surface (the nearest surface may be another capsule's, closer)
    for p in range(4):
        own, _ = signed_distances(samples[owner == p], a[p:p + 1], b[p:p + 1], r0[p:p + 1], r1[p:p + 1])
        np.testing.assert_allclose(own, 0.0, atol=1e-12)
    assert np.all(d <= 1e-12)


def test_gradient_and_gauss_newton_match_finite_differences(scene):
    import copy

    _, views, fitter, x_fit, _ = scene
    x = _raise_left_arm(fitter, x_fit, -0.5)  # the arm out in the free space beside the body
    x[:3] += [0.03, 0.0, 0.02]
    A, g, cost, n_free = fitter.free_space(x, views)
    assert n_free > 10 and cost > 0
    # the gradient is the Huber cost's own (samples both within and beyond its scale)
    h = 1e-7
    g_fd = np.array([(fitter.free_space(x + h * e, views)[2] - fitter.free_space(x - h * e, views)[2]) / (2 * h)
                     for e in np.eye(len(x))])
    np.testing.assert_allclose(g, g_fd, rtol=1e-4, atol=1e-6 * np.abs(g).max())

    # without the Huber loss, the Gauss–Newton matrix is JᵀJ of the residuals
    plain = copy.copy(fitter)
    plain.huber_m, plain.free_space_w = np.inf, 1.0
    A, g, _, _ = plain.free_space(x, views)

    def residuals(x):
        p, R = fitter.pose(x)
        samples = fitter.surface_samples(p, R)
        out = []
        for v in views:
            for s in range(len(samples)):
                # one sample at a time: its residual is √(2 cost)
                c = free_space_normal_equations(samples[s:s + 1], fitter.sample_owner[s:s + 1], fitter.moves,
                                                *fitter.kinematics(x)[2:], v.distance_px, v.depth_m, v.K,
                                                v.T_cam_world, FREE_MARGIN_M, MIN_HEIGHT_M, 1.0, np.inf)[2]
                out.append(np.sqrt(2 * c))
        return np.array(out)

    r = residuals(x)
    assert r.max() > fitter.huber_m  # some samples are beyond the Huber scale: the first check meant something
    J = np.stack([(residuals(x + h * e) - residuals(x - h * e)) / (2 * h) for e in np.eye(len(x))], axis=1)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-4, atol=1e-6 * np.abs(g).max())
    np.testing.assert_allclose(A, J.T @ J, rtol=1e-4, atol=1e-6 * np.abs(A).max())


def test_a_sparsely_seen_arm_stays_inside_the_silhouettes(scene, readings_only_views):
    points, _, fitter, x_fit, p_true = scene
    views = readings_only_views
    # the left arm keeps 3 % of its points (a dark sleeve, a grazing view); the prediction has it
    # lowered 34° — without the free-space term only the prediction's pull and 3 % of the arm
    # decide where it goes.  With the readings behind the background as free space; with the
    # room's no-return pixels too the forearm is 6.5 cm off here (the hand capsules, bigger than
    # the rendered hands, reach out of the silhouettes into the out-of-range room and bend the
    # arm; without the hands' samples 1.2 cm — but on the real clips the hands' samples help:
    # docs/skeleton-fit.md)
    near = fitter.signed_distance(x_fit, points)[1]
    rng = np.random.default_rng(1)
    keep = ~np.isin(near, _LEFT_ARM) | (rng.random(len(points)) < 0.03)
    sparse = points[keep][rng.choice(int(keep.sum()), 1200, replace=False)]
    x_pred = _raise_left_arm(fitter, x_fit, -0.6)
    err_cm = {}
    for name, v in (("without", None), ("with", views)):
        x = fitter.fit_frame(sparse, x_pred, x_pred, views=v).x
        err_cm[name] = 100 * np.linalg.norm(fitter.pose(x)[0][IDX["LForearm"]] - p_true[IDX["LForearm"]])
        err_cm[name + "_cost"] = fitter.free_space(x, views)[2]
    # measured: 2.2 cm with the term, 4.3 cm without; free-space cost 0.0013 against 0.0066
    assert err_cm["with"] < 3.0, err_cm
    assert err_cm["without"] > 1.5 * err_cm["with"], err_cm
    assert err_cm["with_cost"] < 0.3 * err_cm["without_cost"], err_cm


def test_the_rooms_no_return_region_is_free_space_and_dropout_holes_are_not():
    # a 40 × 48 strided image: readings in the lower half (the body and the floor), none above
    # (the room beyond range, where the background has none either), and no-reading holes of
    # 1 and 2 view pixels on the body; one hole where the background does have readings
    h, w = 40, 48
    depth = np.full((h, w), 2.5)
    depth[:20] = 0.0
    unseen = np.zeros((h, w), bool)
    unseen[:20] = True
    holes = [(26, 10, 1), (30, 30, 2), (34, 40, 4)]  # row, column, side in view pixels
    for r, c, side in holes:
        depth[2 * r:2 * r + 2 * side, 2 * c:2 * c + 2 * side] = 0.0
        unseen[2 * r:2 * r + 2 * side, 2 * c:2 * c + 2 * side] = side < 4
    foreground = depth > 0
    view = free_space_view(depth, foreground, 365.0, 365.0, 24.0, 20.0, 2, np.eye(4), unseen)
    z = view.depth_m
    assert np.all(np.isinf(z[:10]))  # the room: free along the whole ray
    assert np.all(z[10:][~np.isinf(z[10:])] >= 0) and not np.isinf(z[10:]).any()
    for r, c, side in holes:  # the holes stay unobserved (no reading), the room's as the body's
        assert np.all(z[r:r + side, c:c + side] == 0.0), (r, c, side)
    assert NO_RETURN_OPEN_PX > 2  # the 2-pixel hole is below the region size
    assert np.all(view.distance_px[:9] > 0) and np.all(view.distance_px[10:] == 0)
    without = free_space_view(depth, foreground, 365.0, 365.0, 24.0, 20.0, 2, np.eye(4))
    assert np.all(without.distance_px == 0) and not np.isinf(without.depth_m).any()


def test_an_arm_raised_into_the_out_of_range_room_is_pulled_back(scene, readings_only_views):
    points, views, fitter, x_fit, p_true = scene
    # above the shoulders the cameras see only the room beyond range; the prediction has the
    # left arm raised 69° (the hand above the shoulder) and the arm keeps 10 % of its points.
    # With only readings as free space the raised arm costs nothing where it is (measured: hand
    # 12.7 cm off the truth; 13.3 cm without any free space); the room's no-return pixels pull
    # it back (6.4 cm)
    near = fitter.signed_distance(x_fit, points)[1]
    rng = np.random.default_rng(1)
    keep = ~np.isin(near, _LEFT_ARM) | (rng.random(len(points)) < 0.10)
    sparse = points[keep][np.random.default_rng(2).choice(int(keep.sum()), 1200, replace=False)]
    x_pred = _raise_left_arm(fitter, x_fit, 1.2)
    assert fitter.pose(x_pred)[0][IDX["LHand"]][1] > fitter.pose(x_fit)[0][IDX["LShoulder"]][1]
    assert fitter.free_space(x_pred, views)[2] > 10 * fitter.free_space(x_pred, readings_only_views)[2]
    err_cm = {}
    for name, v in (("room", views), ("readings only", readings_only_views)):
        x = fitter.fit_frame(sparse, x_pred, x_pred, views=v).x
        err_cm[name] = 100 * np.linalg.norm(fitter.pose(x)[0][IDX["LHand"]] - p_true[IDX["LHand"]])
    assert err_cm["room"] < 10.0, err_cm
    assert err_cm["readings only"] > 1.5 * err_cm["room"], err_cm


def test_frames_carry_the_views_of_cameras_still_in_step(tmp_path, rendered):
    from calibration.background import background_from_frames
    from gtcapture.fit.person import ForegroundFrames, PersonSegmenter, pair_frames
    from gtcapture.layout import DepthStream

    cameras, empty, depth, _ = rendered
    streams = {c: DepthStream(tmp_path / c, cam.intrinsics) for c, cam in cameras.items()}
    for k, d in enumerate(depth[:3]):
        t = 100.0 + k / 30.0
        streams["cam0"].write_frame(k, d["cam0"], t, t)
        if k != 1:  # cam1 dropped a frame
            streams["cam1"].write_frame(k, d["cam1"], t + 0.005, t + 0.005)
    for s in streams.values():
        s.close()
    seg = PersonSegmenter(streams, {c: background_from_frames(empty[c], cam.intrinsics, "empty-room")
                                    for c, cam in cameras.items()}, {c: cam.T_world_cam for c, cam in cameras.items()})
    frames = ForegroundFrames(seg, pair_frames(streams), free_space=True)
    try:
        items = [frames[k] for k in range(3)]
    finally:
        frames.close()
    assert [[v is not None for v in item[2]] for item in items] == [[True, True], [True, False], [True, True]]
    view = items[0][2][0]
    h, w = view.distance_px.shape
    step = 2 * VIEW_STEP  # the segmentation's stride, then the views' own
    assert (h, w) == (-(-cameras["cam0"].intrinsics.height // step), -(-cameras["cam0"].intrinsics.width // step))
    # the person's pixels are not free space, the room around them is
    fg = view.distance_px == 0
    assert 0.01 < fg.mean() < 0.5 and view.distance_px.max() > 10
