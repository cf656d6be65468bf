import numpy as np
import pytest

from gtcapture.camera import depth_to_points
from gtcapture.depth_formats import import_frames, read_depth
from gtcapture.errors import FormatError
from gtcapture.layout import Session


@pytest.mark.parametrize("rel, fmt, median_m", [
    # medians of the valid pixels, from the datasets' decoding rules in the data README
    ("depth/real_kinect_v1/TUM_depth.png", "tum", (2.0, 3.0)),
    ("depth/real_kinect_v1/NYU_depth.pgm", "nyu", (2.5, 4.0)),
    ("depth/real_kinect_v1/SUN_depth.png", "sun", (2.0, 3.5)),
    ("depth/pcl/grabber_sequences/tiff/frame_20121214T142255.814212_depth.tiff", "pcl-tiff", (0.6, 1.2)),
])
def test_real_depth_decodes_to_plausible_metres(shared_data, rel, fmt, median_m):
    img = read_depth(shared_data / rel)
    assert img.source_format == fmt
    assert img.depth_mm.dtype == np.uint16 and img.depth_mm.shape == (480, 640)
    pts, _ = depth_to_points(img.depth_mm, img.intrinsics)
    assert len(pts) > 0.5 * 640 * 480
    assert median_m[0] < np.median(pts[:, 2]) < median_m[1]
    assert pts[:, 2].max() < 10.0  # Kinect v1 class sensors do not see beyond ~10 m


def test_nyu_invalid_raw_is_zero(shared_data):
    raw = np.fromfile(shared_data / "depth/real_kinect_v1/NYU_depth.pgm", dtype="<u2", offset=17).reshape(480, 640)
    img = read_depth(shared_data / "depth/real_kinect_v1/NYU_depth.pgm")
    assert np.all(img.depth_mm[raw == 2047] == 0)
    assert np.all(img.depth_mm[raw < 2047] > 0)


def test_pcl_intrinsics_come_from_sidecar(shared_data):
    img = read_depth(shared_data / "depth/pcl/grabber_sequences/tiff/frame_20121214T142255.814212_depth.tiff")
    assert (img.intrinsics.fx, img.intrinsics.cx, img.intrinsics.cy) == (525.0, 320.0, 240.0)


def test_import_into_layout(shared_data, tmp_path):
    tiffs = sorted((shared_data / "depth/pcl/grabber_sequences/tiff").glob("*_depth.tiff"))
    first = read_depth(tiffs[0])
    s = Session.create(tmp_path / "s", {"cam0": first.intrinsics})
    stream = s.background("cam0")
    assert import_frames(tiffs, stream) == len(tiffs)
    table = stream.validate()
    assert len(table) == len(tiffs)
    np.testing.assert_array_equal(stream.read_frame(0), first.depth_mm)


def test_truncated_pgm(tmp_path):
    p = tmp_path / "cut.pgm"
    p.write_bytes(b"P5 640 480 65535\n" + b"\x00" * 1000)
    with pytest.raises(FormatError, match="cut.pgm.*truncated"):
        read_depth(p)


def test_import_depth_cli_creates_a_session_and_never_overwrites(shared_data, tmp_path):
    from gtcapture.cli import main
    tiffs = sorted((shared_data / "depth/pcl/grabber_sequences/tiff").glob("*_depth.tiff"))
    out = tmp_path / "real"
    args = ["import-depth", str(out), *map(str, tiffs), "--camera", "cam0", "--into", "trial:desk-01"]
    assert main(args) == 0
    session = Session.open(out)
    assert session.intrinsics("cam0").fx == 525.0
    stream = session.trial("desk-01").kinect("cam0")
    assert len(stream.validate()) == len(tiffs)
    np.testing.assert_array_equal(stream.read_frame(1), read_depth(tiffs[1]).depth_mm)
    assert main(args) == 2  # the stream has frames: refused, nothing replaced
    assert len(stream.frames()) == len(tiffs)
