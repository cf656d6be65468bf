import json
from importlib import resources

import numpy as np
import pytest

from fusion.garment import load_garment
from gtcapture.body import SEGMENTS
from gtcapture.errors import FormatError


def test_paper_garment():
    g = load_garment()
    assert len(g.imus) == 38 and len(g.ir_sensors) == 8 and len(g.cpus) == 9
    assert sorted({c.piece for c in g.cpus}) == ["gloves", "hat", "jacket", "pants", "shoes"]
    assert sum(c.piece == "jacket" for c in g.cpus) == 3
    for seg in SEGMENTS:  # at least two IMUs on every tracked segment (paper Sec. III)
        assert len(g.imus_on_segment(seg)) >= 2, seg
    assert any(m.role == "joint" for m in g.imus)
    # IR data travel in packets 6 and 9 (paper Sec. III-B): cpus 5 and 8
    assert sorted({s.cpu for s in g.ir_sensors}) == [5, 8]
    for m in g.imus:
        R = m.R_seg_imu
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], m.normal_seg / np.linalg.norm(m.normal_seg))
    assert g.nominal_positions_seg().shape == (38, 3)


def test_bad_layout_is_named(tmp_path):
    doc = json.loads(resources.files("fusion").joinpath("garment.json").read_text())
    doc["imus"][3]["segment"] = "Tail"
    p = tmp_path / "g.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="g.json.*unknown segment 'Tail'"):
        load_garment(p)
    doc["imus"][3]["segment"] = "LForearm"
    doc["imus"][5]["axis_seg"] = doc["imus"][5]["normal_seg"]
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="IMU 5: normal_seg"):
        load_garment(p)
