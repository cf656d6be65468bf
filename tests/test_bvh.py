"""BVH reading, writing and forward kinematics, on every shared BVH file and on broken files."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture import cli
from gtcapture.bvh import (
    Bvh,
    BvhSkeleton,
    end_site_positions,
    format_bvh,
    forward_kinematics,
    guess_unit,
    vertical_extent,
    write_bvh,
)
from gtcapture.bvh_parse import parse_bvh, read_bvh
from gtcapture.errors import FormatError, InputError

BVH_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh"
BVH_FILES = sorted(BVH_DIR.glob("*/*.bvh"))
_NO_DATA = pytest.param(None, marks=pytest.mark.skip(reason=f"no shared BVH files under {BVH_DIR}"))
FILE_PARAMS = [pytest.param(p, id=f"{p.parent.name}/{p.name}") for p in BVH_FILES] or [_NO_DATA]
# bvhio loads every frame into Python objects (about 1 ms per frame for CMU); the reference
# comparison reads a copy of each file cut to this many frames, cut in the text itself.
BVHIO_FRAMES = 60


def _text_header_facts(text: str) -> tuple[list[str], int, int]:
    """Joint names, declared frame count and channel count read with regular expressions."""
    names = re.findall(r"^\s*(?:ROOT|JOINT)\s+(.+?)\s*$", text, flags=re.M)
    frames = int(re.search(r"^\s*Frames:\s*(\d+)", text, flags=re.M).group(1))
    n_channels = sum(int(n) for n in re.findall(r"^\s*CHANNELS\s+(\d+)", text, flags=re.M))
    return names, frames, n_channels


@pytest.mark.parametrize("path", FILE_PARAMS)
def test_every_shared_file_parses(path):
    text = path.read_text()
    names, frames, n_channels = _text_header_facts(text)
    bvh = read_bvh(path)
    assert list(bvh.skeleton.names) == names
    assert bvh.n_frames == frames
    assert bvh.motion.shape == (frames, n_channels)
    first_row = text.split("Frame Time:")[1].splitlines()[1].split()
    np.testing.assert_array_equal(bvh.motion[0], np.array(first_row, dtype=float))


@pytest.mark.parametrize("path", FILE_PARAMS)
def test_every_shared_file_round_trips_exactly(path, tmp_path):
    bvh = read_bvh(path)
    out = write_bvh(tmp_path / "copy.bvh", bvh)
    again = read_bvh(out)
    assert again.skeleton.names == bvh.skeleton.names
    assert again.skeleton.channels == bvh.skeleton.channels
    np.testing.assert_array_equal(again.skeleton.parents, bvh.skeleton.parents)
    np.testing.assert_allclose(again.skeleton.offsets, bvh.skeleton.offsets, rtol=0, atol=1e-6)
    assert again.skeleton.end_sites.keys() == bvh.skeleton.end_sites.keys()
    for j, v in bvh.skeleton.end_sites.items():
        np.testing.assert_allclose(again.skeleton.end_sites[j], v, rtol=0, atol=1e-6)
    np.testing.assert_allclose(again.motion, bvh.motion, rtol=0, atol=1e-6)
    assert abs(again.frame_time_s - bvh.frame_time_s) <= 1e-9


def _cut_frames(text: str, n: int) -> str:
    head, motion = text.split("MOTION", 1)
    rows = [r for r in motion.splitlines() if r.strip()]
    kept = rows[2:2 + n]
    return head + "MOTION\nFrames: %d\n%s\n%s\n" % (len(kept), rows[1].strip(), "\n".join(kept))


@pytest.mark.parametrize("path", FILE_PARAMS)
def test_forward_kinematics_matches_bvhio(path, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    cut = tmp_path / path.name
    cut.write_text(_cut_frames(path.read_text(), BVHIO_FRAMES))
    bvh = read_bvh(cut)
    positions, R_world = forward_kinematics(bvh)
    body_size = float(np.ptp(positions.reshape(-1, 3), axis=0).max())
    ref = bvhio.readAsHierarchy(str(cut))
    layout = [j for j, _, _ in ref.layout()]
    assert [j.Name for j in layout] == list(bvh.skeleton.names)
    for f in np.linspace(0, bvh.n_frames - 1, 4).astype(int):
        ref.loadPose(int(f))
        ref_pos = np.array([list(j.PositionWorld) for j in layout])
        err = np.abs(ref_pos - positions[f]).max()
        assert err <= 1e-4 * body_size, f"frame {f}: {err} vs body size {body_size}"
    np.testing.assert_allclose(np.swapaxes(R_world, -1, -2) @ R_world, np.broadcast_to(np.eye(3), R_world.shape),
                               atol=1e-12)


def _elementary(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


TWO_JOINTS = """HIERARCHY
ROOT {root}
{{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition {rot}
\tJOINT {child}
\t{{
\t\tOFFSET 1 0 0
\t\tCHANNELS {cch}
\t\tEnd Site
\t\t{{
\t\t\tOFFSET 0 2 0
\t\t}}
\t}}
}}
MOTION
Frames: 1
Frame Time: 0.04
{values}
"""


@pytest.mark.parametrize("order", ["ZXY", "ZYX", "XYZ", "YXZ"])
def test_rotation_channels_multiply_in_file_order(order):
    angles = {"X": 30.0, "Y": -50.0, "Z": 70.0}
    rot = " ".join(a + "rotation" for a in order)
    values = "1 2 3 " + " ".join(str(angles[a]) for a in order) + " 0 0 0"
    bvh = parse_bvh(TWO_JOINTS.format(root="Hips", child="Arm", rot=rot, cch="3 " + rot, values=values))
    R_expected = _elementary(order[0], angles[order[0]]) @ _elementary(order[1], angles[order[1]]) \
        @ _elementary(order[2], angles[order[2]])
    pos, R_world = forward_kinematics(bvh)
    np.testing.assert_allclose(R_world[0, 0], R_expected, atol=1e-12)
    np.testing.assert_allclose(pos[0, 1], [1, 2, 3] + R_expected @ [1, 0, 0], atol=1e-12)
    ends = end_site_positions(bvh, pos, R_world)
    np.testing.assert_allclose(ends[1][0], pos[0, 1] + R_expected @ [0, 2, 0], atol=1e-12)


def test_position_channels_replace_the_offset():
    rot = "Zrotation Xrotation Yrotation"
    text = TWO_JOINTS.format(root="Hips", child="Spine", rot=rot, cch="6 Xposition Yposition Zposition " + rot,
                             values="0 0 0 0 0 0 0 5 0 0 0 90")
    bvh = parse_bvh(text)
    np.testing.assert_allclose(bvh.joint_translations()[0, 1], [0, 5, 0])  # not (1, 5, 0)
    pos, _ = forward_kinematics(bvh)
    np.testing.assert_allclose(pos[0, 1], [0, 5, 0], atol=1e-12)
    # the child's own rotation (90° about y) turns its End Site, not its own position
    ends = end_site_positions(bvh, *forward_kinematics(bvh))
    np.testing.assert_allclose(ends[1][0], [0, 7, 0], atol=1e-12)


def test_line_ends_tabs_scientific_notation_and_odd_names_read_the_same():
    rot = "Zrotation Yrotation Xrotation"
    plain = TWO_JOINTS.format(root="mixamorig:Hips", child="Left Upper Arm", rot=rot, cch="3 " + rot,
                              values="1.5 -2 300 10 20 30 -40 50 60")
    ref = parse_bvh(plain)
    assert ref.skeleton.names == ("mixamorig:Hips", "Left Upper Arm")
    variants = {
        "crlf": plain.replace("\n", "\r\n"),
        "cr": plain.replace("\n", "\r"),
        "spaces": plain.replace("\t", "   "),
        "tabs_between_values": plain.replace("1.5 -2 300", "1.5\t-2\t\t300"),
        "scientific": plain.replace("1.5 -2 300", "1.5E+00 -2e0 3.0e2").replace("0.04", "4e-2"),
        "blank_lines": plain.replace("MOTION\n", "MOTION\n\n\n").replace("{\n", "{\n\n"),
    }
    for name, text in variants.items():
        got = parse_bvh(text, source=name)
        assert got.skeleton.names == ref.skeleton.names, name
        np.testing.assert_array_equal(got.motion, ref.motion, err_msg=name)
        assert got.frame_time_s == ref.frame_time_s, name
    again = parse_bvh(format_bvh(ref))
    assert again.skeleton.names == ref.skeleton.names


def test_from_pose_reproduces_rotations_and_positions(rng):
    names = ("Hip", "Spine", "Head", "Arm")
    parents = np.array([-1, 0, 1, 1])
    offsets = rng.normal(size=(4, 3))
    F = 50
    R_local = Rotation.random(F * 4, random_state=rng).as_matrix().reshape(F, 4, 3, 3)
    root = rng.normal(size=(F, 3))
    for order in ("ZXY", "ZYX"):
        bvh = Bvh.from_pose(names, parents, offsets, {"Head": np.array([0, 1.0, 0])}, root, R_local, 0.01,
                            euler_order=order)
        assert bvh.skeleton.channels[0] == ("Xposition", "Yposition", "Zposition") + tuple(a + "rotation" for a in order)
        assert bvh.skeleton.channels[1] == tuple(a + "rotation" for a in order)
        back = parse_bvh(format_bvh(bvh))
        np.testing.assert_allclose(back.local_rotations(), R_local, atol=1e-9)
        pos, _ = forward_kinematics(back)
        np.testing.assert_allclose(pos[:, 0], root, atol=1e-12)
        np.testing.assert_allclose(pos[:, 1], root + np.einsum("fab,b->fa", R_local[:, 0], offsets[1]), atol=1e-9)


def test_write_refuses_to_overwrite(tmp_path):
    rot = "Zrotation Xrotation Yrotation"
    bvh = parse_bvh(TWO_JOINTS.format(root="Hips", child="A", rot=rot, cch="3 " + rot, values="0 " * 9))
    path = write_bvh(tmp_path / "a.bvh", bvh)
    with pytest.raises(FileExistsError):
        write_bvh(path, bvh)
    write_bvh(path, bvh, overwrite=True)


def test_skeleton_validation():
    with pytest.raises(InputError, match="parent"):
        BvhSkeleton(("a", "b"), np.array([-1, 1]), np.zeros((2, 3)), ((), ()))
    with pytest.raises(InputError, match="unknown channel"):
        BvhSkeleton(("a",), np.array([-1]), np.zeros((1, 3)), (("Wrotation",),))


GOOD = TWO_JOINTS.format(root="Hips", child="Arm", rot="Zrotation Xrotation Yrotation",
                         cch="3 Zrotation Xrotation Yrotation", values="0 1 2 3 4 5 6 7 8")


def _line_of(text: str, needle: str) -> int:
    return next(i + 1 for i, ln in enumerate(text.splitlines()) if needle in ln)


@pytest.mark.parametrize(
    "case, edit, message, line_of",
    [
        ("truncated_motion", lambda t: t.replace("Frames: 1", "Frames: 3"), "truncated", "0 1 2 3 4 5 6 7 8"),
        ("extra_motion_line", lambda t: t + "0 1 2 3 4 5 6 7 8\n", "2 motion lines", None),
        ("unknown_channel", lambda t: t.replace("CHANNELS 3 Z", "CHANNELS 3 W"), "unknown channel", "CHANNELS 3 W"),
        ("channel_count", lambda t: t.replace("CHANNELS 3 Z", "CHANNELS 4 Z"), "says 4", "CHANNELS 4"),
        ("missing_close_brace", lambda t: t.replace("\t}\n}\nMOTION", "\t}\nMOTION"), "unbalanced", "MOTION"),
        ("extra_close_brace", lambda t: t.replace("}\nMOTION", "}\n}  \nMOTION"), "unbalanced", "}  "),
        ("nan_value", lambda t: t.replace("0 1 2 3 4 5 6 7 8", "0 1 2 nan 4 5 6 7 8"), "NaN", "0 1 2 nan"),
        ("non_numeric", lambda t: t.replace("0 1 2 3 4 5 6 7 8", "0 1 2 x3 4 5 6 7 8"), "'x3'", "x3"),
        ("short_row", lambda t: t.replace("0 1 2 3 4 5 6 7 8", "0 1 2 3 4 5 6 7"), "8 values", "0 1 2 3 4 5 6 7"),
        ("nan_offset", lambda t: t.replace("OFFSET 1 0 0", "OFFSET 1 NaN 0"), "NaN", "OFFSET 1 NaN"),
        ("no_hierarchy", lambda t: t.replace("HIERARCHY", "HIERARCHIE"), "HIERARCHY", "HIERARCHIE"),
        ("bad_frame_time", lambda t: t.replace("Frame Time: 0.04", "Frame Time: -1"), "positive", "Frame Time"),
        ("empty_after_motion", lambda t: t.split("Frames:")[0], "end of file", None),
    ],
)
def test_broken_files_raise_format_error_naming_file_and_line(tmp_path, case, edit, message, line_of):
    text = edit(GOOD)
    assert text != GOOD
    path = tmp_path / f"{case}.bvh"
    path.write_text(text)
    with pytest.raises(FormatError, match=message) as info:
        read_bvh(path)
    err = info.value
    assert err.source == str(path) and str(path) in str(err)
    expected_line = _line_of(text, line_of) if line_of else len(text.splitlines())
    assert err.line == expected_line, str(err)


def test_guess_unit_from_height():
    assert guess_unit(1.75)[0] == "m"
    assert guess_unit(172.0)[0] == "cm"
    assert guess_unit(1720.0)[0] == "mm"
    assert guess_unit(68.0)[0] == "inch"
    assert guess_unit(29.0) == ("cmu", 0.0254 / 0.45)
    with pytest.raises(InputError):
        guess_unit(1e6)


def test_cmu_and_scaled_cmu_agree_after_unit_conversion():
    if not BVH_FILES:
        pytest.skip(f"no shared BVH files under {BVH_DIR}")
    cmu = read_bvh(BVH_DIR / "cmu" / "131_01.bvh")
    scaled = read_bvh(BVH_DIR / "cmu" / "scaled_131_01.bvh")
    h_cmu, h_scaled = vertical_extent(cmu), vertical_extent(scaled)
    assert guess_unit(h_cmu)[0] == "cmu" and guess_unit(h_scaled)[0] == "m"
    # bvh11's scaled copy divides by about 17.7; the CMU unit is 0.0254 / 0.45 = 1 / 17.72 m.
    assert h_scaled == pytest.approx(h_cmu * guess_unit(h_cmu)[1], rel=0.01)


def test_cli_summary_and_positions(tmp_path, capsys):
    if not BVH_FILES:
        pytest.skip(f"no shared BVH files under {BVH_DIR}")
    src = BVH_DIR / "bandai_namco" / "dataset-1_run_normal_001.bvh"
    out = tmp_path / "pos.csv"
    assert cli.main(["bvh", str(src), "--positions", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "joints: 22" in printed and "frames: 24" in printed and "30 fps" in printed
    assert "Xposition Yposition Zposition Zrotation Xrotation Yrotation: 22 joints" in printed
    assert "skeleton: bandai_namco (reference pose: frame 0)" in printed
    assert "units guess: cm" in printed
    lines = out.read_text().splitlines()
    bvh = read_bvh(src)
    assert lines[0].split(",")[:4] == ["joint_Root_x", "joint_Root_y", "joint_Root_z", "Hips_x"]
    assert len(lines) == 1 + bvh.n_frames
    table = np.array([ln.split(",") for ln in lines[1:]], dtype=float)
    np.testing.assert_allclose(table, forward_kinematics(bvh)[0].reshape(bvh.n_frames, -1), atol=1e-9)
    # refuses to overwrite, exit code 2 with the path in the message
    assert cli.main(["bvh", str(src), "--positions", str(out)]) == 2
    assert str(out) in capsys.readouterr().err


def test_cli_reports_a_broken_file(tmp_path, capsys):
    path = tmp_path / "broken.bvh"
    path.write_text(GOOD.replace("Frames: 1", "Frames: 2"))
    assert cli.main(["bvh", str(path)]) == 2
    assert f"{path}:" in capsys.readouterr().err


def test_from_pose_validates_its_input():
    names, parents, offsets = ("Hip", "Spine"), np.array([-1, 0]), np.zeros((2, 3))
    R = np.broadcast_to(np.eye(3), (3, 2, 3, 3)).copy()
    with pytest.raises(InputError, match="root_position"):
        Bvh.from_pose(names, parents, offsets, {}, np.zeros((4, 3)), R, 0.01)
    R[1, 1] *= 2.0
    with pytest.raises(InputError, match="rotation"):
        Bvh.from_pose(names, parents, offsets, {}, np.zeros((3, 3)), R, 0.01)
    with pytest.raises(InputError, match="euler_order"):
        Bvh.from_pose(names, parents, offsets, {}, np.zeros((3, 3)), np.eye(3)[None, None].repeat(3, 0).repeat(2, 1), 0.01,
                      euler_order="XXY")
