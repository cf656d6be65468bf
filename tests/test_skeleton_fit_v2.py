"""Skeleton fit v2: the numba kernels against the numpy reference and finite differences, the
zero-phase smoothing, the tracker on rendered frames (hinge elbow bending, a second person
behind the subject, no person), the subject-shape file and camera latencies."""

import numpy as np
import pytest

from gtcapture.body import JOINT_NAMES, BodyDimensions, body_pose_world
from gtcapture.errors import FormatError, InputError
from gtcapture.fit.articulated import ArticulatedFitter, CameraTimes
from gtcapture.fit.capsule_kernel import normal_equations
from gtcapture.fit.joints import FITTED_JOINTS, all_balls
from gtcapture.fit.skeleton import CapsuleBody
from gtcapture.fit.smoothing import lowpass, smooth_rotvec_parameters
from gtcapture.fit.tracking import SubjectShape, track
from gtcapture.layout import DEFAULT_CAMERA_LATENCY_S, Session, read_subject_shape, write_subject_shape
from tests.synthetic import BODY_DIMS as DIMS
from tests.synthetic import JOINT_INDEX as IDX
from tests.synthetic import person_segmenter as segmenter

HUBER_M = 0.015


def _random_state(fitter: ArticulatedFitter, rng: np.random.Generator):
    x = np.concatenate([[0.1, 0.93, 0.2], rng.normal(0.0, 0.3, fitter.n_params - 3)])
    body = CapsuleBody(fitter.dims)
    pts = body.rest[rng.integers(0, len(JOINT_NAMES), 1500)] + rng.normal(0.0, 0.08, (1500, 3)) + [0.1, 0.0, 0.2]
    return x, pts


def _kernel(fitter, x, pts):
    p, R, omega, pivot = fitter.kinematics(x)
    a, b = fitter.capsules(p, R)
    return normal_equations(pts, a, b, fitter.r0, fitter.r1, fitter.moves, omega, pivot, HUBER_M)


def test_kernel_matches_the_numpy_reference(rng):
    fitter = ArticulatedFitter(DIMS, joints=all_balls())  # the v1 parameter layout
    x, pts = _random_state(fitter, rng)
    reference = CapsuleBody(DIMS)
    # the reference neglects the taper in its Jacobian: compare on untapered capsules
    reference.r1 = reference.r0
    fitter.r1 = fitter.r0
    r, J = reference.distance_and_jacobian(x, pts)
    A, g, cost, dist, _ = _kernel(fitter, x, pts)
    w = np.where(np.abs(r) <= HUBER_M, 1.0, HUBER_M / np.abs(r))
    np.testing.assert_allclose(dist, r, atol=1e-12)
    np.testing.assert_allclose(A, J.T @ (w[:, None] * J), atol=1e-9 * np.abs(A).max())
    np.testing.assert_allclose(g, J.T @ (w * r), atol=1e-9 * np.abs(g).max())


def test_kernel_gradient_matches_finite_differences_with_hinges(rng):
    fitter = ArticulatedFitter(DIMS, joints=FITTED_JOINTS)
    x, pts = _random_state(fitter, rng)
    _, g, cost, _, _ = _kernel(fitter, x, pts)
    h = 1e-6
    fd = np.array([(_kernel(fitter, x + h * e, pts)[2] - _kernel(fitter, x - h * e, pts)[2]) / (2 * h)
                   for e in np.eye(len(x))])
    np.testing.assert_allclose(g, fd, rtol=1e-3, atol=1e-4 * np.abs(fd).max())


def test_numba_kinematics_match_body_pose_world(rng):
    fitter = ArticulatedFitter(BodyDimensions(1.8, {"arm": 1.05, "shin": 0.97}))
    x = np.concatenate([[0.0, 0.95, 0.0], rng.normal(0.0, 0.5, fitter.n_params - 3)])
    p, R = fitter.pose(x)
    p_ref, R_ref = body_pose_world(fitter.dims, x[None, :3], fitter.R_local(x)[None])
    np.testing.assert_allclose(p, p_ref[0], atol=1e-12)
    np.testing.assert_allclose(R, R_ref[0], atol=1e-12)


def _surface_points(fitter: ArticulatedFitter, x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points (n, 3) m on the capsules' side surfaces of pose x (ends left out)."""
    a, b = fitter.capsules(*fitter.pose(x))
    k = rng.integers(0, len(a), n)
    t = rng.uniform(0.0, 1.0, n)[:, None]
    axis = b[k] - a[k]
    u = rng.normal(size=(n, 3))
    u -= np.einsum("ni,ni->n", u, axis)[:, None] * axis / np.einsum("ni,ni->n", axis, axis)[:, None]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return a[k] + t * axis + (fitter.r0[k] + t[:, 0] * (fitter.r1[k] - fitter.r0[k]))[:, None] * u


def test_each_camera_is_fitted_at_its_own_exposure_time(rng):
    """cam1 saw the frame 16 ms before cam0 (free-running cameras half a period apart) while
    the body walked on at 1 m/s and the left arm rose at 4 rad/s: fitted as one cloud, the pose
    is a blend of the two times; with each camera's points compared with the pose moved on to
    its time, it is cam0's."""
    fitter = ArticulatedFitter(DIMS)
    x = np.zeros(fitter.n_params)
    x[:3] = [0.0, DIMS.length_m("hip_height"), 0.0]
    velocity = np.zeros(fitter.n_params)
    velocity[2] = 1.0  # m/s forward
    shoulder = 3 + 3 * [j.name for j in FITTED_JOINTS].index("LShoulder")  # the balls before it have 3 DOF
    x[shoulder + 2] = -0.5  # the left arm 30° down
    velocity[shoulder + 2] = 4.0  # rad/s, rising
    offset_s = np.array([0.0, -0.016])
    camera = np.repeat([0, 1], 1000)
    points = np.vstack([_surface_points(fitter, x + o * velocity, 1000, rng) for o in offset_s])
    times = CameraTimes(camera, offset_s, velocity)
    p_true = fitter.pose(x)[0]
    err_mm = {}
    for name, t in (("one cloud", None), ("own times", times)):
        fit = fitter.fit_frame(points, x, iterations=20, times=t)
        err_mm[name] = 1000 * np.linalg.norm(fitter.pose(fit.x)[0] - p_true, axis=1)
    hand = IDX["LHand"]
    assert err_mm["own times"].max() < 4.0, err_mm
    assert err_mm["one cloud"][hand] > 3 * err_mm["own times"][hand], err_mm
    # the residuals come back in the points' order, each camera's against the pose at its time
    fit = fitter.fit_frame(points[::-1], x, iterations=20, times=CameraTimes(camera[::-1], offset_s, velocity))
    at_time = np.concatenate([fitter.signed_distance(fit.x + o * velocity, points[camera == c])[0]
                              for c, o in enumerate(offset_s)])
    np.testing.assert_allclose(fit.residual_m[::-1], at_time, atol=1e-9)
    with pytest.raises(InputError, match="cameras of times.offset_s"):
        fitter.fit_frame(points, x, times=CameraTimes(camera + 1, offset_s, velocity))


def test_hinges_keep_their_axis():
    fitter = ArticulatedFitter(DIMS)
    x = np.zeros(fitter.n_params)
    names = [j.name for j in FITTED_JOINTS]
    x[3 + fitter._dof_start[names.index("LForearm")]] = 0.7
    rv = fitter.rotvecs(x)
    np.testing.assert_allclose(rv[names.index("LForearm")], [0.0, -0.7, 0.0])
    np.testing.assert_allclose(fitter.from_rotvec_layout(fitter.to_rotvec_layout(x)), x)
    # left elbow flexion swings the forearm forward (+z)
    p, _ = fitter.pose(x)
    assert p[IDX["LHand"], 2] - p[IDX["LForearm"], 2] > 0.1


def test_smoothing_is_zero_phase():
    t = np.arange(300) / 30.0
    clean = np.sin(2 * np.pi * 1.0 * t)
    noisy = clean + np.random.default_rng(0).normal(0.0, 0.05, len(t))
    out = lowpass(noisy, 30.0, 6.0)
    # a causal filter at 6 Hz would delay a 1 Hz sine by ≈ 37 ms (≈ 1 frame): none here
    lags = np.arange(-5, 6)
    corr = [np.dot(np.roll(out, -k)[10:-10], clean[10:-10]) for k in lags]
    assert lags[int(np.argmax(corr))] == 0
    assert np.std(out - clean) < 0.75 * np.std(noisy - clean)  # white noise: 6 of its 15 Hz pass
    # rotations: a constant joint rotation stays, sign flips of the quaternion do not matter
    x = np.zeros((40, 6))
    x[:, 3] = np.pi - 0.01
    x[::2, 3] = -(np.pi + 0.01)  # the same rotation, its rotation vector on the other side of ±π
    s = smooth_rotvec_parameters(x, 30.0, 6.0)
    np.testing.assert_allclose(np.abs(s[:, 3]), np.pi - 0.01, atol=1e-6)
    with pytest.raises(InputError, match="cutoff"):
        lowpass(noisy, 30.0, 20.0)


def _frames(seg, depth):
    return [seg.foreground(d) for d in depth]


def test_tracks_a_bending_elbow_and_ignores_a_second_person(rendered):
    cameras, empty, depth, p_true = rendered
    seg = segmenter(cameras, empty)
    frames = _frames(seg, depth)
    # a second person (a 1.7 m column of points, 30 cm wide) 1 m behind the subject from frame 2 on
    rng = np.random.default_rng(1)
    other = np.column_stack([rng.uniform(-0.15, 0.15, 3000), rng.uniform(0.05, 1.7, 3000),
                             rng.uniform(-0.1, 0.1, 3000)]) + [0.1, 0.0, -1.05]
    frames = [f if k < 2 else (np.vstack([f[0], other]), np.r_[f[1], np.zeros(len(other), np.int8)])
              for k, f in enumerate(frames)]
    t_s = np.arange(len(frames)) / 30.0
    fit = track(frames, t_s, shape=SubjectShape(DIMS, 1.0), largest_cluster=seg.largest_cluster,
                smooth_cutoff_hz=None)
    err_cm = 100 * np.linalg.norm(fit.joint_positions_m() - p_true, axis=-1)
    assert err_cm.mean() < 3.0, err_cm.mean(axis=0)
    assert err_cm[:, [IDX["LHand"], IDX["RHand"]]].max() < 8.0
    assert not fit.held.any()
    assert np.all(fit.inlier_fraction > 0.8)  # the second person's points were not taken
    assert np.all(fit.per_segment["LForearm_points_cam0"] + fit.per_segment["LForearm_points_cam1"] > 10)


def test_no_person_is_an_error_naming_the_frame(rendered):
    cameras, empty, _, _ = rendered
    seg = segmenter(cameras, empty)
    nothing = (np.zeros((0, 3)), np.zeros(0, np.int8))
    with pytest.raises(InputError, match="frame 0: no person"):
        track([nothing] * 3, np.arange(3) / 30.0, largest_cluster=seg.largest_cluster)


def test_subject_shape_round_trip_and_bad_file(tmp_path):
    path = tmp_path / "subjects" / "s1.json"
    write_subject_shape(path, 1.74, {"arm": 1.02}, 0.98, source={"trial": "t1"}, clothing_m=0.011)
    d = read_subject_shape(path)
    assert d["height_m"] == 1.74 and d["scale"] == {"arm": 1.02} and d["girth"] == 0.98
    assert d["clothing_m"] == 0.011
    import json
    older = json.loads(path.read_text())
    del older["clothing_m"]
    (tmp_path / "older.json").write_text(json.dumps(older))
    assert read_subject_shape(tmp_path / "older.json")["clothing_m"] == 0.0  # written before it was fitted
    regions = {"trunk": 0.97, "head": 1.0, "arms": 1.03, "legs": 1.05}  # a girth per body region
    write_subject_shape(tmp_path / "regions.json", 1.74, {}, regions, source={})
    assert read_subject_shape(tmp_path / "regions.json")["girth"] == regions
    with pytest.raises(InputError, match="unknown girth regions"):
        ArticulatedFitter(DIMS, girth={"belly": 1.1})
    with pytest.raises(FileExistsError):
        write_subject_shape(path, 1.7, {}, 1.0, source={})
    path.write_text('{"format": "gtcapture-subject", "height_m": 1.7}')
    with pytest.raises(FormatError, match="girth"):
        read_subject_shape(path)


def test_camera_latency_default_and_recorded(tmp_path, rendered):
    cameras, _, _, _ = rendered
    session = Session.create(tmp_path / "s", {c: cam.intrinsics for c, cam in cameras.items()})
    assert session.camera_latency_s("cam0") == DEFAULT_CAMERA_LATENCY_S
    path = session.path / "cameras" / "cam1.json"
    import json
    d = json.loads(path.read_text())
    d["latency_s"] = 0.021
    path.write_text(json.dumps(d))
    assert session.camera_latency_s("cam1") == 0.021
    d["latency_s"] = 21
    path.write_text(json.dumps(d))
    with pytest.raises(FormatError, match="latency_s"):
        session.camera_latency_s("cam1")


def test_pair_frames_pairs_exposure_times(tmp_path):
    from gtcapture.fit.person import pair_frames
    from gtcapture.layout import DepthStream
    from gtcapture.sim.kinect import kinect_intrinsics
    intr = kinect_intrinsics("v2")
    streams = {c: DepthStream(tmp_path / c, intr) for c in ("cam0", "cam1")}
    blank = np.zeros((intr.height, intr.width), np.uint16)
    for i, t in enumerate([10.030, 10.063]):  # exposures 10.000, 10.033 with 30 ms latency
        streams["cam0"].write_frame(i, blank, t, t)
    for i, t in enumerate([10.012, 10.045, 10.078]):  # exposures 10.002, 10.035, 10.068 with 10 ms
        streams["cam1"].write_frame(i, blank, t, t)
    for s in streams.values():
        s.close()
    # by host time cam0 10.030 pairs with cam1 10.045 and 10.063 with 10.078; by exposure 0-0 and 1-1
    pairs = pair_frames(streams, {"cam0": 0.030, "cam1": 0.010})
    assert list(pairs.frames["cam1"]) == [0, 1]
    np.testing.assert_allclose(pairs.t_host_s, [10.0, 10.033], atol=1e-12)
    np.testing.assert_allclose(pairs.gap_s, [0.002, 0.002], atol=1e-9)
    assert list(pair_frames(streams).frames["cam1"]) == [1, 2]


def test_a_camera_that_dropped_frames_is_left_out(tmp_path, rendered):
    from calibration.background import background_from_frames
    from gtcapture.fit.person import ForegroundFrames, PersonSegmenter, pair_frames
    from gtcapture.layout import DepthStream

    cameras, empty, depth, _ = rendered
    streams = {c: DepthStream(tmp_path / c, cam.intrinsics) for c, cam in cameras.items()}
    for k, d in enumerate(depth):
        t = 100.0 + k / 30.0
        streams["cam0"].write_frame(k, d["cam0"], t, t)
        if k not in (2, 3):  # cam1 dropped two frames
            streams["cam1"].write_frame(k, d["cam1"], t + 0.005, t + 0.005)
    for s in streams.values():
        s.close()
    seg = PersonSegmenter(streams, {c: background_from_frames(empty[c], cam.intrinsics, "empty-room")
                                    for c, cam in cameras.items()}, {c: cam.T_world_cam for c, cam in cameras.items()})
    loaded = {}
    for workers in (2, 0):  # read ahead on two threads, or each frame when asked for: the same frames
        frames = ForegroundFrames(seg, pair_frames(streams), workers=workers)
        reads, load = [], frames._load
        frames._load = lambda k, load=load, reads=reads: reads.append(k) or load(k)
        try:
            loaded[workers] = [frames[k] for k in range(len(frames))]
            assert frames[len(frames) - 1] is loaded[workers][-1]  # asked again: not read again
        finally:
            frames.close()
        assert sorted(reads) == list(range(len(frames)))
        seen = [set(np.unique(camera).tolist()) for _, camera in loaded[workers]]
        assert seen == [{0, 1}, {0, 1}, {0}, {0}, {0, 1}, {0, 1}]
    for (p2, c2), (p0, c0) in zip(loaded[2], loaded[0]):
        np.testing.assert_array_equal(p2, p0)
        np.testing.assert_array_equal(c2, c0)
