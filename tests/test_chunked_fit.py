"""Chunks of a long trial's fit: their plan and the stitch (on synthetic fits with known seams)."""

import numpy as np
import pytest

from gtcapture.body import BodyDimensions
from gtcapture.cli.chunked_fit import plan_chunks, stitch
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
