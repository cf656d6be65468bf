"""Which ground-truth joints to trust, from the fit's gt/confidence.csv.

A paper joint (parent and child segment) is confident in a frame when the fit saw the frame
(`predicted` is 0: it had enough of the subject's points and did not keep its prediction), the
fit's lost-track detector accepted its pose (`lost` is 0; a frame whose pose came from a
re-initialisation, `recovered` = 1, is kept: that pose won against every hypothesis on the
frame's points and passed the detector) and
each of its two segments explains at least MIN_SEGMENT_POINTS points (within 3 cm of its
surface, all cameras together; the columns <Segment>_points_<cam>).  A fit without per-segment
columns (capsules-v1) is trusted everywhere.
"""

from __future__ import annotations

import numpy as np

from gtcapture.body import PAPER_JOINTS

MIN_SEGMENT_POINTS = 20


def confident_joints(columns: dict[str, np.ndarray], min_segment_points: int = MIN_SEGMENT_POINTS) -> np.ndarray:
    """(F, 12) bool in PAPER_JOINTS order from the confidence table {column: (F,)}."""
    F = len(columns["t_host_s"])
    ok = np.ones((F, len(PAPER_JOINTS)), bool)
    for flag in ("predicted", "lost"):
        if flag in columns:
            ok &= (columns[flag] == 0)[:, None]
    for k, joint in enumerate(PAPER_JOINTS):
        for segment in (joint.parent, joint.child):
            cols = [c for c in columns if c.startswith(f"{segment}_points_")]
            if cols:
                ok[:, k] &= np.sum([columns[c] for c in cols], axis=0) >= min_segment_points
    return ok
