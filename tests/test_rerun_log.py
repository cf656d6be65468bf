"""trial.rrd read back with rerun's own reader (rerun.chunk.RrdReader): what the viewer needs."""

from collections import defaultdict

import cv2
import numpy as np
import pytest
import rerun as rr

from eval.rerun_log import (
    TIMELINE,
    CameraTrack,
    CapsuleTrack,
    ImuTrack,
    Series,
    SkeletonTrack,
    TrialRecording,
    bone_errors_deg,
    bone_strips,
    error_colors,
    write_trial_recording,
)
from eval.viewer_blueprint import trial_blueprint
from gtcapture.body import JOINT_NAMES, PAPER_JOINTS, PARENT_INDEX, tpose_positions
from gtcapture.camera import CameraIntrinsics
from gtcapture.frames import make_transform

N_FRAMES = 12
KNOWN_ERROR_DEG = {"Left shoulder": 30.0, "Right shin": 50.0}  # others 5°


def _recording(tmp_path):
    t_s = 100.0 + np.arange(N_FRAMES) / 30.0  # a trial clock that does not start at 0
    pos = np.repeat(tpose_positions()[None], N_FRAMES, axis=0)
    errors = np.full((N_FRAMES, 12), 5.0)
    for k, j in enumerate(PAPER_JOINTS):
        errors[:, k] = KNOWN_ERROR_DEG.get(j.name, 5.0)
    bone_err = bone_errors_deg(errors, PARENT_INDEX, JOINT_NAMES, [j.child for j in PAPER_JOINTS])
    est = pos + [0.02, 0.0, 0.0]
    est[-1] = np.nan  # no estimate on the last frame: the garment skeleton is not drawn there
    intr = CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    rng = np.random.default_rng(0)
    depth = (2000 + rng.integers(0, 50, size=(48, 64))).astype(np.uint16)
    png = cv2.imencode(".png", depth)[1].tobytes()
    cam_t = t_s[::3]
    cameras = {cam: CameraTrack(make_transform(np.eye(3), [x, 1.0, -3.0]), cam_t,
                                [rng.normal(size=(40 + i, 3)) for i in range(len(cam_t))], [png] * len(cam_t),
                                intr, color)
               for cam, x, color in (("cam0", -1.0, (0, 170, 200)), ("cam1", 1.0, (240, 90, 160)))}
    n_imu = 2
    R = np.broadcast_to(np.eye(3), (N_FRAMES, n_imu, 3, 3))
    imus = ImuTrack(pos[:, [7, 8]], R, R)
    body = CapsuleTrack(pos[:, [7, 8]], pos[:, [8, 9]], np.array([0.03, 0.025]))
    series = [Series(f"errors/arms/{j.name.replace(' ', '_')}", j.name, t_s, errors[:, k]) for k, j in
              enumerate(PAPER_JOINTS)] + [Series("fit/inliers", "inliers (%)", t_s, np.full(N_FRAMES, 95.0))]
    data = TrialRecording(t_s, JOINT_NAMES, PARENT_INDEX, [
        SkeletonTrack("ground_truth", "ground truth (Kinect fit)", pos, (60, 200, 90), 0.014),
        SkeletonTrack("garment", "garment IMUs", est, (255, 170, 40), 0.012, error_colors(bone_err)),
        SkeletonTrack("truth", "simulator truth", pos - 0.01, (100, 100, 100), 0.004)],
        cameras, imus, body, series, {"report": "# Report", "legend": "legend"}, recording_id="trial-x")
    blueprint = trial_blueprint(cameras=list(cameras), motion_s=(0.1, float(t_s[-1] - t_s[0])), error_max_deg=60.0,
                                has_body=True, has_ir=False)
    path = write_trial_recording(tmp_path / "trial.rrd", data, blueprint)
    return path, data, errors


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path, data, errors = _recording(tmp_path_factory.mktemp("rrd"))
    reader = rr.chunk.RrdReader(str(path))
    chunks = list(reader.stream())
    return path, data, errors, reader, chunks


def _columns(chunks):
    """{entity: {column name: [record batches' columns]}} and the set of timeline names."""
    by_entity = defaultdict(lambda: defaultdict(list))
    timelines = set()
    for ch in chunks:
        rb = ch.to_record_batch()
        timelines.update(ch.timeline_names)
        for name in rb.schema.names:
            by_entity[ch.entity_path][name].append(rb.column(name))
    return by_entity, timelines


def test_no_3d_content_under_a_pinhole(recording):
    _, _, _, _, chunks = recording
    cols, _ = _columns(chunks)
    pinholes = [e for e, c in cols.items() if "Pinhole:image_from_camera" in c]
    points = [e for e, c in cols.items() if "Points3D:positions" in c]
    assert sorted(pinholes) == ["/world/cam0/image", "/world/cam1/image"]
    assert "/world/cam0/points" in points and "/world/cam1/points" in points
    for p in points:
        assert not any(p == h or p.startswith(h + "/") for h in pinholes), p
    # every camera also has its depth image, encoded, under its pinhole
    for cam in ("cam0", "cam1"):
        assert "EncodedDepthImage:blob" in cols[f"/world/{cam}/image"]


def test_one_timeline_spanning_the_trial(recording):
    _, data, _, _, chunks = recording
    cols, timelines = _columns(chunks)
    assert timelines == {TIMELINE}  # no log_time
    times = np.concatenate([np.asarray(col.cast("int64")) for c in cols.values() for col in c.get(TIMELINE, [])])
    assert times.min() == 0
    assert times.max() == pytest.approx((data.t_s[-1] - data.t_s[0]) * 1e9, abs=1e3)


def test_entity_and_archetype_counts(recording):
    _, data, _, _, chunks = recording
    cols, _ = _columns(chunks)
    archetypes = defaultdict(set)
    for entity, c in cols.items():
        for name in c:
            if ":" in name:
                archetypes[name.split(":")[0]].add(entity)
    assert len(archetypes["LineStrips3D"]) == 3  # ground truth, garment, simulator truth
    assert len(archetypes["Points3D"]) == 3 + 2  # each skeleton's joints, each camera's cloud
    assert archetypes["Arrows3D"] == {"/world/imus/mounting", "/world/imus/estimated"}
    assert archetypes["Capsules3D"] == {"/world/body"}
    assert len(archetypes["Scalars"]) == 13  # 12 joint errors + the fit's confidence
    assert archetypes["TextDocument"] == {"/docs/report", "/docs/legend"}
    assert archetypes["AnnotationContext"] == {"/world"}
    # whole streams in one column each: one temporal chunk per skeleton entity, a row per frame
    bones = [ch for ch in chunks if ch.entity_path == "/world/ground_truth/bones" and not ch.is_static]
    assert sum(ch.num_rows for ch in bones) == N_FRAMES


def test_bone_colour_follows_its_joint_error(recording):
    _, _, errors, _, chunks = recording
    cols, _ = _columns(chunks)
    colors = cols["/world/garment/bones"]["LineStrips3D:colors"][0]
    child = np.flatnonzero(PARENT_INDEX >= 0)
    rows = [np.asarray(colors[f].values, dtype=np.uint32) for f in range(len(colors))]
    assert [len(r) for r in rows] == [len(child)] * (N_FRAMES - 1) + [0]  # none where the estimate is missing

    def rgba(rgb):
        return (int(rgb[0]) << 24) | (int(rgb[1]) << 16) | (int(rgb[2]) << 8) | 0xFF

    # the bone from LShoulder to LForearm is the left upper arm: the "Left shoulder" angle's 30°
    upper_arm = int(np.flatnonzero(child == JOINT_NAMES.index("LForearm"))[0])
    shin = int(np.flatnonzero(child == JOINT_NAMES.index("RFoot"))[0])
    spine = int(np.flatnonzero(child == JOINT_NAMES.index("LowerSpine"))[0])  # the pelvis: no joint angle
    assert rows[0][upper_arm] == rgba(error_colors(30.0))
    assert rows[0][shin] == rgba(error_colors(50.0))
    assert rows[0][spine] == rgba(error_colors(np.nan))
    assert error_colors(30.0).tolist() != error_colors(5.0).tolist()


def test_blueprint_is_stored(recording):
    _, _, _, reader, _ = recording
    (blueprint,) = reader.blueprints()
    views = defaultdict(int)
    for ch in reader.stream(store=blueprint):
        rb = ch.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            for v in rb.column("ViewBlueprint:class_identifier").to_pylist():
                views[v[0] if isinstance(v, list) else v] += 1
    assert dict(views) == {"3D": 1, "TextDocument": 2, "TimeSeries": 3, "2D": 2}


def test_skeleton_labels_and_joint_names(recording):
    _, _, _, _, chunks = recording
    cols, _ = _columns(chunks)
    context = str(cols["/world"]["AnnotationContext:context"][0])
    for label in ("ground truth (Kinect fit)", "garment IMUs", "simulator truth", "LForearm", "Head"):
        assert label in context


def test_written_atomically(recording):
    path = recording[0]
    assert not list(path.parent.glob(".*.tmp"))


def test_bone_strips_shape():
    pos = tpose_positions()
    strips = bone_strips(np.repeat(pos[None], 3, axis=0), PARENT_INDEX)
    assert strips.shape == (3, len(JOINT_NAMES) - 1, 2, 3)
    np.testing.assert_array_equal(strips[0, 0, 1], pos[1])


@pytest.mark.slow
def test_evaluate_writes_the_trial_and_session_recordings(imu_session_copy):
    """ingest → fuse → evaluate SESSION (no depth, ground truth = the simulator's): every part of
    trial.rrd the files allow, the motion start for `gtcapture view`, and session.rrd's Table III."""
    from eval.trial_recording import motion_start_timeline_s
    from gtcapture.cli import main

    session = imu_session_copy
    trial = session.trial("lower-arms-01")
    for argv in (["ingest", str(trial.path)], ["fuse", str(trial.path)]):
        assert main(argv) == 0
    assert main(["evaluate", str(session.path)]) == 0  # the other trial has no joint angles: skipped
    start_s = motion_start_timeline_s(session.trial("lower-arms-01"))
    with np.load(trial.orientations_path) as z:
        tpose_s = z["tpose_window_s"]
    chunks = list(rr.chunk.RrdReader(str(trial.rrd_path)).stream())
    cols, timelines = _columns(chunks)
    assert timelines == {TIMELINE}
    assert {"/world/ground_truth/bones", "/world/garment/bones", "/world/imus/estimated", "/docs/report",
            "/docs/legend"} <= set(cols)
    assert "/world/truth/bones" not in cols  # the ground truth is the simulator's own motion here
    assert len([e for e in cols if e.startswith("/errors/")]) == 12
    assert len([e for e in cols if e.startswith("/ir/")]) == 8
    assert "Trial lower-arms-01" in cols["/docs/report"]["TextDocument:text"][0].to_pylist()[0][0]
    # the motion starts where fuse's T-pose window ends, inside the recording (which starts within
    # half a second of the window: the first ground-truth frame with a garment estimate)
    t_ns = np.concatenate([np.asarray(c.cast("int64")) for c in cols["/world/garment/bones"][TIMELINE]])
    assert tpose_s[1] - tpose_s[0] - 0.5 <= start_s < t_ns.max() / 1e9
    # during the T-pose the recovered mountings equal the calibration: no displacement yet
    head = cols["/displacement/Head"]
    t_disp = np.concatenate([np.asarray(c.cast("int64")) for c in head[TIMELINE]]) / 1e9
    values = np.concatenate([np.asarray(c.flatten()) for c in head["Scalars:scalars"]])
    t0 = np.asarray(cols["/world/garment/bones"][TIMELINE][0].cast("int64"))[0] / 1e9
    in_tpose = (t_disp > 0.2) & (t_disp < start_s - 0.2)
    assert in_tpose.sum() > 10 and t0 == 0.0
    assert np.nanmax(values[in_tpose]) < 3.0
    (table,) = [ch for ch in rr.chunk.RrdReader(str(session.path / "session.rrd")).stream()
                if ch.entity_path == "/docs/table_iii"]
    (text,) = table.to_record_batch().column("TextDocument:text").to_pylist()[0]
    assert "| lower-arms |" in text
