"""Chunks of a long trial's fit: their plan and the stitch (on synthetic fits with known seams),
and the capsules-v2 fit in chunks against the unchunked one on a simulated trial with depth."""

import json
import shutil

import numpy as np
import pytest

from gtcapture.body import BodyDimensions
from gtcapture.cli.chunked_fit import Chunk, fit_body, fit_chunk, plan_chunks, stitch
from gtcapture.errors import InputError
from gtcapture.fit.skeleton import FREE_JOINTS, SequenceFit


def test_plan_covers_every_frame_once_with_lead_ins():
    for n, size, overlap in [(1, 300, 30), (150, 60, 20), (2250, 300, 30), (301, 300, 30), (449, 300, 30)]:
        chunks = plan_chunks(n, size, overlap)
        kept = np.concatenate([np.arange(c.start, c.stop) for c in chunks])
        np.testing.assert_array_equal(kept, np.arange(n))
        assert chunks[0].lead_in == 0 and all(c.lead_in == overlap for c in chunks[1:])
        assert all(c.stop - c.start >= size / 2 for c in chunks[1:])  # no sliver at the end
    assert [(c.start, c.stop) for c in plan_chunks(449, 300, 30)] == [(0, 449)]
    assert len(plan_chunks(2250, 300, 30)) == 8  # a 75 s trial: 7 × 300 frames and one of 150
    with pytest.raises(InputError, match="overlap"):
        plan_chunks(100, 10, 20)


def _fit(dims, x):
    n = len(x)
    return SequenceFit(dims, x, np.full(n, 500), np.full(n, 0.01), np.ones(n))


def test_stitch_keeps_each_chunk_and_blends_only_the_end_of_the_lead_in():
    rng = np.random.default_rng(3)
    dims = BodyDimensions(1.7)
    n = 50
    x = np.cumsum(rng.normal(scale=0.01, size=(n, 3 + 3 * len(FREE_JOINTS))), axis=0)
    x[:, 1] += 1.0
    t = 100.0 + np.arange(n) / 30
    chunks = plan_chunks(n, 20, 6)
    fits, times = [], []
    for c in chunks:
        xc = x[c.frames].copy()
        xc[: c.lead_in // 2] += 0.5  # the cold start of the lead-in's first half is not used
        fits.append(_fit(dims, xc))
        times.append(t[c.frames])
    out, t_out, seam_mm = stitch(chunks, fits, times)
    np.testing.assert_allclose(out.x, x, atol=1e-12)
    np.testing.assert_array_equal(t_out, t)
    np.testing.assert_allclose(seam_mm, 0.0, atol=1e-9)
    assert len(out.n_points) == n and out.dims == dims

    # a later chunk 1 cm off at the end of its lead-in: that is the seam, and the blend moves
    # towards it over the lead-in's last half
    fits[1].x[: chunks[1].lead_in, :3] += [0.01, 0.0, 0.0]
    out, _, seam_mm = stitch(chunks, fits, times)
    np.testing.assert_allclose(seam_mm[0], 10.0, atol=1e-6)
    lead, start = chunks[1].lead_in, chunks[1].start
    shift = out.x[start - lead:start, 0] - x[start - lead:start, 0]
    np.testing.assert_allclose(shift[: lead - lead // 2], 0.0, atol=1e-12)
    assert np.all(np.diff(shift[lead - lead // 2 - 1:]) > 0) and shift[-1] < 0.01


def test_stitch_checks_the_chunk_lengths():
    dims = BodyDimensions(1.7)
    chunks = plan_chunks(40, 20, 4)
    with pytest.raises(InputError, match="covers"):
        stitch(chunks, [_fit(dims, np.zeros((20, 42))), _fit(dims, np.zeros((20, 42)))],
               [np.zeros(20), np.zeros(20)])


# -- capsules-v2 in chunks on a simulated trial with depth -------------------------------------

SEAM = 110  # 3.7 s: the arms are lowering from the T-pose (held to 3 s), at their fastest
LEAD_IN = 10


@pytest.fixture(scope="module")
def depth_trial(tmp_path_factory):
    """A simulated 5 s arm-swing trial with both Kinects' depth, calibrated with the simulator's
    true extrinsics (the fit is what is tested, not the calibration)."""
    from gtcapture.layout import Session
    from gtcapture.sim.session import SimulationConfig, simulate_session

    out = tmp_path_factory.mktemp("chunked") / "s"
    simulate_session(out, SimulationConfig(motion="arm-swing", seconds=5.0, trials=1, seed=1, board_poses=3),
                     progress=False)
    shutil.copy(out / "truth" / "extrinsics.json", out / "calibration.json")
    session = Session.open(out)
    return session.trial(session.trial_ids()[0])


def test_chunked_v2_fit_agrees_with_the_unchunked_one_across_a_seam_in_motion(depth_trial):
    """Chunks [0, SEAM) and [SEAM, end) (the second fitted from SEAM − LEAD_IN, mid-motion, from
    track()'s start hypotheses) stitched, against `gtcapture fit`'s unchunked fit.  The fit
    subsamples each frame's points at random, so the yardstick is the unchunked fit again with
    another seed: the chunked fit may differ from the unchunked one by no more than that does."""
    from gtcapture.cli.batch_tasks import Seconds, fit_stitch
    from gtcapture.cli.fit import fit_trial_v2
    from gtcapture.cli.stage_keys import command_settings
    from gtcapture.stage_files import read_confidence_csv

    trial = depth_trial
    settings = command_settings(["fit", str(trial.path)])  # gtcapture fit's defaults: capsules-v2
    body = fit_body(trial, settings)
    unchunked, t_s, _ = fit_trial_v2(trial)
    reseeded, _, _ = fit_trial_v2(trial, seed=1)
    assert body.source == "fitted" and body.shape == unchunked.shape  # one body: the unchunked fit's
    n = len(t_s)
    chunks = [Chunk(0, 0, SEAM, 0), Chunk(1, SEAM, n, LEAD_IN)]
    fits = [fit_chunk(trial, c, settings, body) for c in chunks]
    stitched, t_out, seam_mm = stitch(chunks, [f[0] for f in fits], [f[1] for f in fits])
    np.testing.assert_array_equal(t_out, t_s)

    p = unchunked.joint_positions_m()
    around = slice(SEAM - 3, SEAM + 3)
    speed_mps = np.linalg.norm(np.diff(p[around], axis=0), axis=-1).max(axis=1) / np.diff(t_s[around])
    assert speed_mps.min() > 0.5  # the seam is in the middle of motion
    d_mm = 1000 * np.linalg.norm(stitched.joint_positions_m() - p, axis=-1)
    noise_mm = 1000 * np.linalg.norm(reseeded.joint_positions_m() - p, axis=-1)
    near = slice(SEAM - LEAD_IN, SEAM + LEAD_IN)
    print(f"chunked vs unchunked: {d_mm.mean():.2f} mm mean, {d_mm.max():.1f} mm max, {d_mm[near].max():.1f} mm "
          f"max within {LEAD_IN} frames of the seam; another seed: {noise_mm.mean():.2f} mm mean, "
          f"{noise_mm.max():.1f} mm max; seam {seam_mm[0]:.1f} mm")
    assert d_mm.mean() <= 1.5 * noise_mm.mean() and d_mm.max() <= 1.5 * noise_mm.max()
    assert d_mm[near].max() <= 1.5 * noise_mm.max() and seam_mm[0] <= 1.5 * noise_mm.max()
    # smoothed over the whole, not per chunk: no jump at the seam larger than the motion's own steps
    steps_mm = 1000 * np.linalg.norm(np.diff(stitched.joint_positions_m(), axis=0), axis=-1).max(axis=1)
    assert steps_mm[SEAM - 1] <= steps_mm[SEAM - LEAD_IN:SEAM + LEAD_IN].max()

    # the batch's last task writes it as `gtcapture fit` does, with the chunking in the provenance
    parts = {"settings": {**settings, "chunk_frames": SEAM, "overlap_frames": LEAD_IN}}
    none = Seconds(0.0, 0.0)
    fit_stitch(str(trial.path), "test-key", parts, (body, none), [(c, *f, none) for c, f in zip(chunks, fits)])
    confidence = read_confidence_csv(trial.confidence_path)
    assert len(confidence["t_host_s"]) == n and {"predicted", "lost", "recovered"} <= set(confidence)
    entry = json.loads((trial.path / "trial.json").read_text())["provenance"]["gt/skeleton.bvh"]
    assert entry["settings"]["model"] == "capsules-v2" and entry["settings"]["shape"] == "fitted"
    assert entry["settings"]["seam_mm"] == [round(float(seam_mm[0]), 2)] and entry["key"] == "test-key"


def test_the_v1_baseline_goes_through_the_same_chunks(depth_trial):
    """`--model capsules-v1`: the body is the height from the T-pose of frame 0, chunks are v1
    fits (no smoothing pass: a plain SequenceFit).  The seam is sensitive to v1's start on frame
    0 (its right elbow was 76–85 mm off with an earlier noise draw, a 47–52 mm seam; 4.0 mm with
    the noise terms per hold and the hinged elbows)."""
    from gtcapture.cli.stage_keys import command_settings
    from gtcapture.fit.tracking import TrackResult

    settings = command_settings(["fit", str(depth_trial.path), "--model", "capsules-v1"])
    body = fit_body(depth_trial, settings)
    truth = json.loads((depth_trial.session.truth_dir / "session.json").read_text())["subject"]
    assert body.source == "fitted" and abs(body.shape.dims.height_m - truth["height_m"]) < 0.05
    chunks = [Chunk(0, 0, 4, 0), Chunk(1, 4, 8, 2)]
    fits = [fit_chunk(depth_trial, c, settings, body) for c in chunks]
    out, t_s, seam_mm = stitch(chunks, [f[0] for f in fits], [f[1] for f in fits])
    assert not isinstance(out, TrackResult) and len(out.x) == len(t_s) == 8
    assert out.dims.height_m == body.shape.dims.height_m and seam_mm[0] < 30.0  # still the held T-pose
    given = fit_body(depth_trial, {**settings, "height": 1.7})
    assert given.source == "given" and given.shape.dims.height_m == 1.7
