import numpy as np
import pytest

from gtcapture.body import (
    JOINT_NAMES,
    PAPER_JOINTS,
    PARENT_INDEX,
    SEGMENTS,
    BodyDimensions,
    segment_index,
    tpose_offsets,
    tpose_positions,
)
from gtcapture.errors import InputError


def test_hierarchy_is_topological_and_ipi_named():
    assert JOINT_NAMES[0] == "Hip" and PARENT_INDEX[0] == -1
    assert all(PARENT_INDEX[j] < j for j in range(1, len(JOINT_NAMES)))
    for side in "LR":
        chain = [side + n for n in ("Clavicle", "Shoulder", "Forearm", "Hand")]
        for parent, child in zip(chain, chain[1:]):
            assert PARENT_INDEX[segment_index(child)] == segment_index(parent)


def test_paper_joint_table():
    assert len(SEGMENTS) == 13 and len(PAPER_JOINTS) == 12
    assert {j.child for j in PAPER_JOINTS} | {"Hip"} == set(SEGMENTS)
    for j in PAPER_JOINTS:  # every parent segment is an ancestor of its child
        k = segment_index(j.child)
        ancestors = []
        while PARENT_INDEX[k] >= 0:
            k = PARENT_INDEX[k]
            ancestors.append(JOINT_NAMES[k])
        assert j.parent in ancestors


@pytest.mark.parametrize("height", [1.55, 1.75, 1.95])
def test_tpose_scales_with_height(height):
    pos = tpose_positions(BodyDimensions(height))
    _, ends = tpose_offsets(BodyDimensions(height))
    head_top = pos[segment_index("Head")][1] + ends["Head"][1]
    assert head_top == pytest.approx(height, rel=1e-9)
    toe_end = pos[segment_index("LToe")] + ends["LToe"]
    assert toe_end[1] == pytest.approx(0.0, abs=1e-9)  # feet on the floor
    # arms straight out along ±x at shoulder height 0.818 H (Winter)
    arm = pos[segment_index("LHand")] - pos[segment_index("LShoulder")]
    assert arm[1] == 0 and arm[2] == 0 and arm[0] == pytest.approx((0.186 + 0.146) * height)
    assert pos[segment_index("LShoulder")][1] == pytest.approx(0.818 * height)
    # left/right mirror
    li, ri = segment_index("LFoot"), segment_index("RFoot")
    np.testing.assert_allclose(pos[li] * [-1, 1, 1], pos[ri])


def test_dimension_validation():
    with pytest.raises(InputError, match="metres, not cm"):
        BodyDimensions(175.0)
    with pytest.raises(InputError, match="unknown body scale"):
        BodyDimensions(1.7, {"wingspan": 1.1})
    long_arms = tpose_positions(BodyDimensions(1.7, {"arm": 1.1}))
    base = tpose_positions(BodyDimensions(1.7))
    i = segment_index("LForearm")
    assert long_arms[i][0] - base[i][0] == pytest.approx(0.1 * 0.186 * 1.7)
