"""The on-disk layout of sessions and trials: the contract between stages (docs/formats.md).

```
session/
  session.json                 {"format": "gtcapture-session", "version": 1, "cameras": [...],
                                "garment": ..., "software_version": ..., "created_utc": ...}
  cameras/<cam>.json           CameraIntrinsics.to_dict()
                               (+ optional "latency_s", Session.camera_latency_s)
  subjects/<subject>.json      a subject's fitted body shape (write_subject_shape)
  calibration/board/<cam>/     a DepthStream (the whiteboard recording)
  calibration.json             {"cameras": {<cam>: {"T_world_cam": 4×4 nested list, metres}}, "qa": {...}}
  background/<cam>/            a DepthStream of the empty room (optional)
  trials/<trial_id>/trial.json
  trials/<trial_id>/kinect/<cam>/    a DepthStream
  trials/<trial_id>/wearable/packets.bin, imu.npz, ...
  trials/<trial_id>/gt/, eval/, trial.rrd
  truth/                       simulator only
```
A DepthStream directory holds ``depth/000000.png`` … (uint16 PNG, millimetres, 0 = no reading)
and ``frames.csv`` with columns ``frame,t_device_s,t_host_s``.

Everything is written atomically (gtcapture.atomic); creating over an existing session or
trial raises instead of overwriting.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

import gtcapture
from gtcapture import atomic
from gtcapture.camera import CameraIntrinsics
from gtcapture.errors import FormatError, InputError
from gtcapture.frames import check_transform
from gtcapture.tables import write_csv

SESSION_FORMAT = "gtcapture-session"
SESSION_VERSION = 1
_CAMERA_NAME = re.compile(r"^cam\d+$")
_TRIAL_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
FRAMES_CSV_COLUMNS = ("frame", "t_device_s", "t_host_s")
# A camera's exposure-to-host latency when cameras/<cam>.json gives none: our assumption for a
# Kinect over USB (the simulator's cameras draw theirs from 20–40 ms); override per camera
# with "latency_s" in cameras/<cam>.json or `gtcapture fit --latency`.
DEFAULT_CAMERA_LATENCY_S = 0.030
SUBJECT_FORMAT = "gtcapture-subject"


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise InputError(f"missing {what}", source=str(path))
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise FormatError(f"{what} is not valid JSON ({e.msg})", source=str(path), line=e.lineno) from e


@dataclass(frozen=True)
class DepthFrames:
    """The frames.csv table of a stream: frame (N,) int64, t_device_s (N,), t_host_s (N,) float64."""

    frame: np.ndarray
    t_device_s: np.ndarray
    t_host_s: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    def nearest_to_host_time(self, t_host_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The frame nearest in host time to each of t_host_s (M,) s (ties go to the earlier frame).

        Returns frame (M,) int64 indices of this stream and offset_s (M,) t_host(frame) − t_host_s.
        """
        if len(self) == 0:
            raise InputError("the stream has no frames")
        t_host_s = np.asarray(t_host_s, dtype=np.float64)
        right = np.clip(np.searchsorted(self.t_host_s, t_host_s), 0, len(self) - 1)
        left = np.clip(right - 1, 0, len(self) - 1)
        pick = np.where(np.abs(self.t_host_s[left] - t_host_s) <= np.abs(self.t_host_s[right] - t_host_s), left, right)
        return self.frame[pick], self.t_host_s[pick] - t_host_s


class DepthStream:
    """One camera's depth recording: ``<dir>/depth/NNNNNN.png`` plus ``<dir>/frames.csv``.

    Frames are appended with `write_frame`; `close()` writes frames.csv atomically (a stream
    without frames.csv is incomplete and fails `validate`).
    """

    def __init__(self, path: str | Path, intrinsics: CameraIntrinsics | None = None):
        self.path = Path(path)
        self.intrinsics = intrinsics
        self._rows: list[tuple[int, float, float]] = []

    @property
    def frames_path(self) -> Path:
        return self.path / "frames.csv"

    @property
    def depth_dir(self) -> Path:
        return self.path / "depth"

    def frame_path(self, frame: int) -> Path:
        return self.depth_dir / f"{frame:06d}.png"

    def write_frame(self, frame: int, depth_mm: np.ndarray, t_device_s: float, t_host_s: float) -> None:
        """Write one depth image (H, W) uint16 millimetres; timestamps in seconds on each clock."""
        if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
            raise InputError(f"depth frame must be a 2-D uint16 array in mm, got {depth_mm.dtype} {depth_mm.shape}")
        if self.intrinsics is not None and depth_mm.shape != (self.intrinsics.height, self.intrinsics.width):
            raise InputError(f"depth frame {depth_mm.shape} does not match camera "
                             f"{self.intrinsics.height}×{self.intrinsics.width}", source=str(self.path))
        ok, png = cv2.imencode(".png", depth_mm)
        if not ok:
            raise OSError(f"could not encode frame {frame} of {self.path}")
        atomic.write_bytes(self.frame_path(frame), png.tobytes(), overwrite=False)
        self.note_frame(frame, t_device_s, t_host_s)

    def note_frame(self, frame: int, t_device_s: float, t_host_s: float) -> None:
        """List a frame whose PNG is already on disk (written by `write_frame`, or found by a
        recovery of a killed recording) in the frames.csv that `close` writes."""
        self._rows.append((int(frame), float(t_device_s), float(t_host_s)))

    def close(self) -> None:
        """Write frames.csv (atomically) for the frames written through this object; refuses to
        replace an existing frames.csv (a closed recording is never rewritten)."""
        write_csv(self.frames_path, FRAMES_CSV_COLUMNS, sorted(self._rows), float_format=["{}", "{!r}", "{!r}"],
                  overwrite=False)

    def frames(self) -> DepthFrames:
        """Read frames.csv; raises FormatError naming the file and line on bad rows."""
        path = self.frames_path
        if not path.is_file():
            raise InputError("missing frames.csv (stream not closed or not recorded)", source=str(path))
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
        if not rows or tuple(rows[0]) != FRAMES_CSV_COLUMNS:
            raise FormatError(f"header must be {','.join(FRAMES_CSV_COLUMNS)}", source=str(path), line=1)
        frame, t_dev, t_host = [], [], []
        for line_no, row in enumerate(rows[1:], start=2):
            try:
                frame.append(int(row[0]))
                t_dev.append(float(row[1]))
                t_host.append(float(row[2]))
            except (ValueError, IndexError) as e:
                raise FormatError(f"bad row {row!r}: expected frame,t_device_s,t_host_s", source=str(path),
                                  line=line_no) from e
        out = DepthFrames(np.array(frame, dtype=np.int64), np.array(t_dev), np.array(t_host))
        if not (np.all(np.isfinite(out.t_device_s)) and np.all(np.isfinite(out.t_host_s))):
            bad = int(np.flatnonzero(~(np.isfinite(out.t_device_s) & np.isfinite(out.t_host_s)))[0])
            raise FormatError("timestamps must be finite seconds", source=str(path), line=bad + 2)
        for name, values in (("frame indices", out.frame), ("t_device_s", out.t_device_s), ("t_host_s", out.t_host_s)):
            if len(out) > 1 and np.any(np.diff(values) <= 0):
                bad = int(np.flatnonzero(np.diff(values) <= 0)[0])
                raise FormatError(f"{name} must be strictly increasing", source=str(path), line=bad + 3)
        return out

    def read_frame(self, frame: int) -> np.ndarray:
        """Read one frame as (H, W) uint16 millimetres; raises FormatError for a wrong PNG type."""
        return read_depth_png(self.frame_path(frame), self.intrinsics)

    def validate(self) -> DepthFrames:
        """Check frames.csv and that every listed PNG exists; returns the frames table."""
        table = self.frames()
        missing = [int(i) for i in table.frame if not self.frame_path(int(i)).is_file()]
        if missing:
            raise InputError(f"{len(missing)} depth frames listed in frames.csv are missing "
                             f"(first: {self.frame_path(missing[0]).name})", source=str(self.path))
        if len(table):
            self.read_frame(int(table.frame[0]))
        return table


def recording_name(into: str) -> tuple[str, str | None]:
    """A recording's name → ("board" | "background" | "trial", the trial id or None); checked
    before anything is opened or created."""
    if into in ("board", "background"):
        return into, None
    if into.startswith("trial:") and len(into) > len("trial:"):
        return "trial", into.split(":", 1)[1]
    raise InputError(f"the recording must be board, background or trial:ID, got {into!r}")


def read_depth_png(path: Path, intrinsics: CameraIntrinsics | None = None) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG; (H, W) uint16 millimetres."""
    path = Path(path)
    if not path.is_file():
        raise InputError("missing depth frame", source=str(path))
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError("not a readable image (corrupt or truncated PNG?)", source=str(path))
    if img.dtype != np.uint16 or img.ndim != 2:
        raise FormatError(f"expected a single-channel 16-bit PNG in mm, got {img.dtype} with shape {img.shape}",
                          source=str(path))
    if intrinsics is not None and img.shape != (intrinsics.height, intrinsics.width):
        raise FormatError(f"image is {img.shape[1]}×{img.shape[0]}, camera is {intrinsics.width}×{intrinsics.height}",
                          source=str(path))
    return img


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the last chunk of every complete PNG (length 0, CRC)


def depth_png_complete(path: Path) -> bool:
    """Whether a depth PNG exists with a PNG signature and ends with its IEND chunk: a cheap check
    (16 bytes read) that finds missing and truncated frames before any is decoded."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(_PNG_SIGNATURE))
            f.seek(0, 2)
            if f.tell() < len(_PNG_SIGNATURE) + len(_PNG_IEND):
                return False
            f.seek(-len(_PNG_IEND), 2)
            return head == _PNG_SIGNATURE and f.read() == _PNG_IEND
    except OSError:
        return False


class Trial:
    """A trial directory inside a session; see the module docstring for its contents."""

    def __init__(self, session: "Session", trial_id: str):
        self.session = session
        self.trial_id = trial_id
        self.path = session.path / "trials" / trial_id

    @classmethod
    def open(cls, path: str | Path) -> "Trial":
        """The Trial of a trial directory SESSION/trials/<trial_id> (its session is opened and checked)."""
        path = Path(path).resolve()
        if not (path / "trial.json").is_file():
            raise InputError("not a trial directory (no trial.json)", source=str(path))
        return Session.open(path.parent.parent).trial(path.name)

    @property
    def meta(self) -> dict:
        return _read_json(self.path / "trial.json", "trial.json")

    def record_outputs(self, stage: str, outputs: list[Path], **settings) -> None:
        """Note in trial.json's "provenance" which stage wrote `outputs` (paths inside the trial),
        with what settings, software version and when — so a dataset regenerated in batches
        says how each file was made.  trial.json is rewritten atomically."""
        meta = self.meta
        entry = {"stage": stage, "software_version": gtcapture.__version__,
                 "utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "settings": settings}
        provenance = meta.setdefault("provenance", {})
        for path in outputs:
            provenance[Path(path).resolve().relative_to(self.path.resolve()).as_posix()] = entry
        atomic.write_json(self.path / "trial.json", meta)

    def kinect(self, camera: str) -> DepthStream:
        return DepthStream(self.path / "kinect" / camera, self.session.intrinsics(camera))

    @property
    def wearable_dir(self) -> Path:
        return self.path / "wearable"

    @property
    def packets_path(self) -> Path:
        return self.wearable_dir / "packets.bin"

    @property
    def imu_path(self) -> Path:
        return self.wearable_dir / "imu.npz"

    @property
    def ingest_report_path(self) -> Path:
        return self.wearable_dir / "ingest_report.json"

    @property
    def orientations_path(self) -> Path:
        return self.wearable_dir / "orientations.npz"

    @property
    def joint_angles_path(self) -> Path:
        return self.wearable_dir / "joint_angles.csv"

    @property
    def gt_dir(self) -> Path:
        return self.path / "gt"

    @property
    def skeleton_path(self) -> Path:
        return self.gt_dir / "skeleton.bvh"

    @property
    def confidence_path(self) -> Path:
        return self.gt_dir / "confidence.csv"

    @property
    def eval_dir(self) -> Path:
        return self.path / "eval"

    @property
    def report_path(self) -> Path:
        return self.eval_dir / "report.md"

    @property
    def rrd_path(self) -> Path:
        return self.path / "trial.rrd"

    def validate(self) -> None:
        """Check trial.json and every camera stream; raises InputError naming what is wrong."""
        self.meta
        for cam in self.session.camera_names:
            stream = self.kinect(cam)
            if not stream.path.is_dir():
                raise InputError(f"trial has no recording for camera {cam}", source=str(stream.path))
            stream.validate()


class Session:
    """A studio session: fixed cameras, a calibration, trials.  Use `create` or `open`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    # -- creation and opening -------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, cameras: dict[str, CameraIntrinsics], *, garment: str | None = None,
               extra: dict | None = None) -> "Session":
        """Create a new session directory; refuses to touch an existing session.json."""
        path = Path(path)
        if (path / "session.json").exists():
            raise FileExistsError(f"{path} already holds a session; choose a new directory")
        if not cameras:
            raise InputError("a session needs at least one camera")
        for name in cameras:
            if not _CAMERA_NAME.match(name):
                raise InputError(f"camera names are cam0, cam1, …; got {name!r}")
        session = cls(path)
        for name, intr in cameras.items():
            atomic.write_json(session.path / "cameras" / f"{name}.json", intr.to_dict())
        meta = {
            "format": SESSION_FORMAT,
            "version": SESSION_VERSION,
            "cameras": sorted(cameras, key=lambda c: int(c[3:])),
            "garment": garment,
            "software_version": gtcapture.__version__,
            "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        meta.update(extra or {})
        atomic.write_json(session.path / "session.json", meta, overwrite=False)
        return session

    @classmethod
    def open(cls, path: str | Path) -> "Session":
        """Open and check an existing session (session.json and every camera's intrinsics)."""
        session = cls(path)
        meta = session.meta
        if meta.get("format") != SESSION_FORMAT:
            raise FormatError(f"not a gtcapture session (format={meta.get('format')!r})",
                              source=str(session.path / "session.json"))
        for cam in session.camera_names:
            session.intrinsics(cam)
        return session

    @property
    def meta(self) -> dict:
        return _read_json(self.path / "session.json", "session.json")

    @property
    def camera_names(self) -> list[str]:
        return list(self.meta["cameras"])

    def intrinsics(self, camera: str) -> CameraIntrinsics:
        path = self.path / "cameras" / f"{camera}.json"
        if camera not in self.camera_names:
            raise InputError(f"session has no camera {camera!r} (cameras: {self.camera_names})",
                             source=str(self.path / "session.json"))
        return CameraIntrinsics.from_dict(_read_json(path, f"intrinsics of {camera}"), source=str(path))

    # -- recordings ---------------------------------------------------------------------------
    def board(self, camera: str) -> DepthStream:
        return DepthStream(self.path / "calibration" / "board" / camera, self.intrinsics(camera))

    def background(self, camera: str) -> DepthStream:
        return DepthStream(self.path / "background" / camera, self.intrinsics(camera))

    def camera_latency_s(self, camera: str) -> float:
        """Exposure-to-host-arrival latency of a camera, s: cameras/<cam>.json's optional
        "latency_s", else DEFAULT_CAMERA_LATENCY_S."""
        path = self.path / "cameras" / f"{camera}.json"
        value = _read_json(path, f"intrinsics of {camera}").get("latency_s", DEFAULT_CAMERA_LATENCY_S)
        if not isinstance(value, (int, float)) or not 0.0 <= value < 1.0:
            raise FormatError(f"latency_s must be seconds in [0, 1), got {value!r}", source=str(path))
        return float(value)

    def subject_path(self, subject: str) -> Path:
        """subjects/<subject>.json: the subject's fitted body shape (`write_subject_shape`)."""
        if not _TRIAL_ID.match(subject):
            raise InputError(f"subject ids are letters, digits, '_', '.', '-'; got {subject!r}")
        return self.path / "subjects" / f"{subject}.json"

    def recording(self, camera: str, into: str, *, source: str) -> DepthStream:
        """The stream `into` names for one camera: "board", "background" or "trial:ID" (a trial's
        kinect stream; the trial is created, noting `source` in trial.json, if it does not exist)."""
        kind, trial_id = recording_name(into)
        if kind == "board":
            return self.board(camera)
        if kind == "background":
            return self.background(camera)
        trial = self.trial(trial_id) if trial_id in self.trial_ids() else self.create_trial(trial_id, source=source)
        return trial.kinect(camera)

    @property
    def truth_dir(self) -> Path:
        return self.path / "truth"

    # -- trials -------------------------------------------------------------------------------
    def create_trial(self, trial_id: str, **meta) -> Trial:
        if not _TRIAL_ID.match(trial_id):
            raise InputError(f"trial ids are letters, digits, '_', '-', '.'; got {trial_id!r}")
        trial = Trial(self, trial_id)
        atomic.write_json(trial.path / "trial.json", {"trial_id": trial_id, **meta}, overwrite=False)
        return trial

    def trial(self, trial_id: str) -> Trial:
        trial = Trial(self, trial_id)
        if not (trial.path / "trial.json").is_file():
            raise InputError(f"no trial {trial_id!r} (have: {self.trial_ids()})", source=str(self.path))
        return trial

    def trial_ids(self) -> list[str]:
        trials = self.path / "trials"
        return sorted(p.name for p in trials.iterdir() if (p / "trial.json").is_file()) if trials.is_dir() else []

    # -- calibration --------------------------------------------------------------------------
    @property
    def calibration_path(self) -> Path:
        return self.path / "calibration.json"

    def read_calibration(self) -> dict[str, np.ndarray]:
        """T_world_cam (4, 4) float64 metres per camera from calibration.json."""
        return read_extrinsics(self.calibration_path, self.camera_names)

    def validate(self) -> None:
        """Check the whole session: cameras, board and background streams present, every trial."""
        for cam in self.camera_names:
            board = self.board(cam)
            if board.path.exists():
                board.validate()
            bg = self.background(cam)
            if bg.path.exists():
                bg.validate()
        for tid in self.trial_ids():
            self.trial(tid).validate()


def extrinsics_to_json(T_world_cam: dict[str, np.ndarray]) -> dict:
    """{cam: {"T_world_cam": 4×4 nested list}} after validating each transform."""
    return {cam: {"T_world_cam": check_transform(T, f"T_world_{cam}").tolist()} for cam, T in T_world_cam.items()}


def read_extrinsics(path: Path, cameras: list[str] | None = None) -> dict[str, np.ndarray]:
    """Read {"cameras": {cam: {"T_world_cam": …}}} (calibration.json or truth/extrinsics.json)."""
    data = _read_json(Path(path), "calibration")
    cams = data.get("cameras")
    if not isinstance(cams, dict):
        raise FormatError('expected a "cameras" object', source=str(path))
    out = {}
    for cam in cameras or sorted(cams):
        if cam not in cams:
            raise InputError(f"no extrinsics for camera {cam}", source=str(path))
        try:
            out[cam] = check_transform(np.array(cams[cam]["T_world_cam"], dtype=np.float64), f"T_world_{cam}")
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(f"camera {cam}: T_world_cam must be a 4×4 rigid transform ({e})", source=str(path)) from e
    return out


def write_subject_shape(path: Path, height_m: float, scale: dict[str, float], girth: float | dict[str, float], *,
                        source: dict, clothing_m: float = 0.0, overwrite: bool = False) -> Path:
    """Write subjects/<id>.json: {"format": "gtcapture-subject", "version": 1, "height_m",
    "scale" {BodyDimensions scale key: multiplier}, "girth" (capsule radius multiplier: one
    number, or {body region: multiplier}), "clothing_m" (added to every clothed capsule's
    radius, m), "source" (where it was fitted: trial, frames)}."""
    girth = {k: float(v) for k, v in girth.items()} if isinstance(girth, dict) else float(girth)
    return atomic.write_json(Path(path), {"format": SUBJECT_FORMAT, "version": 1, "height_m": float(height_m),
                                          "scale": {k: float(v) for k, v in scale.items()}, "girth": girth,
                                          "clothing_m": float(clothing_m), "source": source}, overwrite=overwrite)


def read_subject_shape(path: Path) -> dict:
    """subjects/<id>.json → {"height_m": float, "scale": {key: float}, "girth": float or {region:
    float} (one number in files written before the regions were fitted), "clothing_m": float
    (0 in files written before it was fitted), "source": dict}."""
    d = _read_json(Path(path), "subject shape")
    if d.get("format") != SUBJECT_FORMAT:
        raise FormatError(f"not a subject shape (format={d.get('format')!r})", source=str(path))
    try:
        return {"height_m": float(d["height_m"]), "scale": {str(k): float(v) for k, v in d["scale"].items()},
                "girth": ({str(k): float(v) for k, v in d["girth"].items()} if isinstance(d["girth"], dict)
                          else float(d["girth"])),
                "clothing_m": float(d.get("clothing_m", 0.0)),
                "source": d.get("source", {})}
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise FormatError(f"subject shape needs height_m, scale {{key: number}} and girth ({e})",
                          source=str(path)) from None
