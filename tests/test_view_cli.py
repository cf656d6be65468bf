import pytest

from gtcapture.camera import CameraIntrinsics
from gtcapture.cli import build_parser, main
from gtcapture.cli.view import recordings, web_url
from gtcapture.errors import InputError
from gtcapture.layout import Session

CAM = CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)


def test_view_is_a_command():
    args = build_parser().parse_args(["view", "some/trial", "--web", "--port", "9191"])
    assert args.web and args.port == 9191


def test_recordings_of_a_trial_and_a_session(tmp_path):
    session = Session.create(tmp_path / "s", {"cam0": CAM})
    a, b = session.create_trial("a-01"), session.create_trial("b-01")
    with pytest.raises(InputError, match="evaluate"):
        recordings(a.path)
    with pytest.raises(InputError, match="no trial has a recording"):
        recordings(session.path)
    assert main(["view", str(a.path)]) == 2  # a clear error, not a traceback
    with pytest.raises(InputError, match="neither a trial"):
        recordings(tmp_path)
    a.rrd_path.write_bytes(b"rrd")
    a.record_outputs("evaluate", [a.rrd_path], motion_start_s=2.5)
    assert recordings(a.path) == ([a.rrd_path], 2.5)
    b.rrd_path.write_bytes(b"rrd")
    (session.path / "session.rrd").write_bytes(b"rrd")
    files, start = recordings(session.path)
    assert files == [a.rrd_path, b.rrd_path, session.path / "session.rrd"]
    assert start == 2.5


def test_web_url_points_the_page_at_the_data_server():
    assert web_url(9090, 9091) == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9091%2Fproxy"
