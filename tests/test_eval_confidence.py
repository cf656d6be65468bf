"""Which fitted ground-truth joints evaluate trusts (eval.confidence)."""

import numpy as np

from eval.confidence import MIN_SEGMENT_POINTS, confident_joints
from gtcapture.body import PAPER_JOINTS, SEGMENTS


def test_joints_need_a_fitted_frame_and_points_on_both_segments():
    F = 6
    cols = {"frame": np.arange(F), "t_host_s": np.arange(F) / 30.0, "predicted": np.array([0, 0, 1, 0, 0, 0]),
            "lost": np.array([0, 0, 0, 0, 1, 0]), "recovered": np.array([0, 0, 0, 0, 0, 1])}
    for s in SEGMENTS:
        cols[f"{s}_points_cam0"] = np.full(F, 15)
        cols[f"{s}_points_cam1"] = np.full(F, 15)
    cols["LForearm_points_cam0"][3] = 0  # the left forearm seen by cam1 alone, too little
    cols["LForearm_points_cam1"][3] = MIN_SEGMENT_POINTS - 1
    ok = confident_joints(cols)
    names = [j.name for j in PAPER_JOINTS]
    assert ok[[0, 1]].all()
    assert not ok[2].any()  # the frame kept its prediction
    assert not ok[4].any()  # the detector judged the track lost
    assert ok[5].all()  # a re-initialised pose that passed the detector is trusted
    assert not ok[3, names.index("Left forearm")]
    assert ok[3, [k for k, n in enumerate(names) if n != "Left forearm"]].all()  # the upper arm is its parent only


def test_a_fit_without_per_segment_columns_is_trusted():
    cols = {"frame": np.arange(3), "t_host_s": np.arange(3) / 30.0, "inlier_fraction": np.ones(3)}
    assert confident_joints(cols).all()
