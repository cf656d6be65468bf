"""The studio simulator: a whole synthetic session in the on-disk layout a real studio writes,
plus the truth behind it (truth/, docs/simulator.md).

One session = one subject and one camera setup: the whiteboard recording and empty-room
frames (gtcapture.sim.board), then N trials of one motion.  Per trial: the body surface posed
by the motion and rendered by both virtual Kinects on their own free-running clocks
(gtcapture.sim.kinect.record_stream), the garment's sensors synthesised with garment
displacement (gtcapture.sim.garment) and sent through the garment emulator into
wearable/packets.bin (fusion.emulator.write_capture), and truth/<trial_id>/:
motion.bvh, imu_samples.npz, imu_clean.npz, mountings.npz, joint_angles.npz, segments.npz,
clocks.json.

Time.  Each recording has its own true time starting at 0; on the session's timeline
recordings follow each other with a pause.  The base station's (host) clock reads
true time + host_offset_s, host_offset_s = session host offset + the recording's start on
the session timeline.

Determinism: every random choice comes from child generators of one SeedSequence(seed), one per
purpose (subject, cameras, board, each trial's motion / garment / packets / rendering), so the
truth of a trial does not depend on whether depth is rendered.
"""

from __future__ import annotations

import json
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from fusion.emulator import write_capture
from fusion.garment import Garment, load_garment
from gtcapture import atomic
from gtcapture.body import PAPER_JOINTS, SEGMENTS, BodyDimensions, body_pose_world
from gtcapture.errors import InputError
from gtcapture.layout import Session, extrinsics_to_json
from gtcapture.sim.body_surface import BodySurface, IrRayCaster
from gtcapture.sim.garment import DisplacementModel, GarmentTruth, simulate_garment
from gtcapture.sim.motion import TPOSE_HOLD_S, Motion, bvh_motion
from gtcapture.sim.programs import MOTION_TYPES, procedural_motion
from gtcapture.skeleton_maps import load_joint_map

if TYPE_CHECKING:  # gtcapture.sim.kinect (open3d) is imported only when depth is rendered
    from gtcapture.sim.kinect import CameraClock, DepthCamera

TRUTH_RATE_HZ = 100.0
PAUSE_BETWEEN_RECORDINGS_S = 20.0


@dataclass
class SimulationConfig:
    """What to simulate.

    motion : one of MOTION_TYPES or a path to a .bvh file.  seconds : trial length, s (None =
    the motion's natural length).  speed : speed factor.  trials : number of trials.
    kinect : "v2" or "v1".  seed : the session's seed.  depth : render the Kinect streams
    (False = skip board, background and trial depth: fast runs for tests and fusion work).
    repetitions : per trial (None = as many as fit in `seconds`, else 3).
    workers : processes rendering depth (the board recording and each trial; one camera
    each; started once for the session); 1 = in this process.
    effects_off : Kinect effects to switch off (gtcapture.sim.sensor_effects.EFFECT_NAMES);
    () = every effect of the sensor on.  effects_on : effects to switch on beyond the
    sensor's defaults (e.g. multipath, modelled but off by default); effects_off wins.
    joint_map : a JSON file {body joint: source joint} for a BVH skeleton no built-in map fits.
    """

    motion: str = "upper-arms"
    seconds: float | None = None
    speed: float = 1.0
    trials: int = 1
    kinect: str = "v2"
    seed: int = 0
    depth: bool = True
    repetitions: int | None = None
    board_poses: int = 24
    background_frames: int = 10
    workers: int = 2
    effects_off: tuple[str, ...] = ()
    effects_on: tuple[str, ...] = ()
    joint_map: str | None = None
    displacement: DisplacementModel = field(default_factory=DisplacementModel)

    def validate(self) -> None:
        """Cheap checks of the settings (the motions themselves are made, and so checked, before
        simulate_session writes or renders anything)."""
        if self.motion not in MOTION_TYPES and not str(self.motion).lower().endswith(".bvh"):
            raise InputError(f"--motion must be one of {list(MOTION_TYPES)} or a .bvh file, got {self.motion!r}")
        if self.motion not in MOTION_TYPES and not Path(self.motion).is_file():
            raise InputError("no such BVH file", source=str(self.motion))
        if self.joint_map is not None and self.motion in MOTION_TYPES:
            raise InputError(f"a joint map retargets a BVH file; motion {self.motion!r} is procedural")
        if self.seconds is not None and not self.seconds > TPOSE_HOLD_S:
            raise InputError(f"seconds must exceed the {TPOSE_HOLD_S} s T-pose hold, got {self.seconds}")
        if not 0.2 <= self.speed <= 3.0:
            raise InputError(f"speed factor must be within 0.2–3, got {self.speed}")
        if self.repetitions is not None and self.repetitions < 1:
            raise InputError(f"repetitions must be ≥ 1, got {self.repetitions}")
        if self.trials < 1:
            raise InputError(f"trials must be ≥ 1, got {self.trials}")
        if self.workers < 1:
            raise InputError(f"workers must be ≥ 1, got {self.workers}")
        if self.kinect not in ("v1", "v2"):
            raise InputError(f"kinect must be v1 or v2, got {self.kinect!r}")
        from gtcapture.sim.sensor_effects import EFFECT_NAMES

        unknown = [n for n in (*self.effects_off, *self.effects_on) if n not in EFFECT_NAMES]
        if unknown:
            raise InputError(f"unknown Kinect effects {unknown}; expected some of {list(EFFECT_NAMES)}")


@dataclass(frozen=True)
class Subject:
    """A simulated subject: body dimensions and girth."""

    name: str
    dims: BodyDimensions
    girth_scale: float

    @classmethod
    def random(cls, rng: np.random.Generator, name: str = "sim-subject-1") -> "Subject":
        """Heights 1.55–1.95 m (the paper's 12 adults), segment lengths ±4 %, girths 0.9–1.15."""
        scale = {k: float(rng.uniform(0.96, 1.04)) for k in ("arm", "forearm", "thigh", "shin", "shoulder_width",
                                                             "hip_width", "torso", "foot")}
        return cls(name, BodyDimensions(float(rng.uniform(1.55, 1.95)), scale), float(rng.uniform(0.9, 1.15)))

    def to_dict(self) -> dict:
        return {"name": self.name, "height_m": self.dims.height_m, "scale": dict(self.dims.scale),
                "girth_scale": self.girth_scale}


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _write_json(path: Path, obj) -> None:
    atomic.write_text(path, json.dumps(obj, indent=1, default=_json_default) + "\n", overwrite=False)


def make_motion(config: SimulationConfig, dims: BodyDimensions, rng: np.random.Generator) -> Motion:
    """The trial's motion: a procedural program (walking starts 1 m behind the origin so its
    strides stay in the cameras' overlap) or the BVH file retargeted."""
    if config.motion in MOTION_TYPES:
        start = (0.0, -1.0) if config.motion == "walking" else (0.0, 0.0)
        return procedural_motion(config.motion, dims=dims, repetitions=config.repetitions, speed=config.speed,
                                 seconds=config.seconds, rng=rng, start_world_m=start)
    joint_map = load_joint_map(config.joint_map) if config.joint_map else None
    return bvh_motion(config.motion, dims=dims, seconds=config.seconds, speed=config.speed, joint_map=joint_map)


def write_truth(trial_truth_dir: Path, motion: Motion, truth: GarmentTruth) -> None:
    """truth/<trial_id>/ files except clocks.json (owners.md contract 3)."""
    from gtcapture.bvh import write_bvh
    from gtcapture.retarget import body_bvh

    t = np.arange(0.0, motion.duration_s, 1.0 / TRUTH_RATE_HZ)
    root, R_local = motion.pose(t)
    write_bvh(trial_truth_dir / "motion.bvh", body_bvh(motion.dims, root, R_local, 1.0 / TRUTH_RATE_HZ))
    truth.samples.save(trial_truth_dir / "imu_samples.npz")
    truth.clean.save(trial_truth_dir / "imu_clean.npz")
    atomic.write_npz(trial_truth_dir / "mountings.npz", t_s=truth.t_s, q_seg_imu=truth.q_seg_imu,
                     p_seg_imu_m=truth.p_seg_imu_m, p_seg_ir_m=truth.p_seg_ir_m, dir_seg_ir=truth.dir_seg_ir)
    atomic.write_npz(trial_truth_dir / "joint_angles.npz", t_s=truth.t_s, q_parent_child=truth.q_parent_child,
                     joint_names=np.array([j.name for j in PAPER_JOINTS]))
    atomic.write_npz(trial_truth_dir / "segments.npz", t_s=truth.t_s, q_world_seg=truth.q_world_seg,
                     q_world_imu=truth.q_world_imu, R_earth_world=truth.R_earth_world,
                     segment_names=np.array(SEGMENTS))


def _render_camera(stream, camera, clock, motion: Motion, surface: BodySurface, rng: np.random.Generator,
                   host_offset_s: float, progress=None) -> dict:
    """Render one camera's (DepthCamera) depth stream of a trial (in a worker process or inline)."""
    from gtcapture.sim.kinect import record_stream

    def scene_at(t_s: float):
        root, R_local = motion.pose(np.array([t_s]))
        p, R = body_pose_world(motion.dims, root, R_local)
        return [surface.posed(p[0], R[0])]

    return record_stream(stream, camera, clock, scene_at, motion.duration_s, rng, host_offset_s, progress=progress)


def _render_trial(trial, cameras: dict, clocks: dict, motion: Motion, surface: BodySurface, rngs: dict,
                  host_offset_s: float, pool, bar) -> dict:
    """Both cameras of a trial, in the session's render pool (None = in this process)."""
    from gtcapture.sim.kinect import record_in_parallel

    jobs = {cam: (_render_camera, (trial.kinect(cam), dc, clocks[cam], motion, surface, rngs[cam], host_offset_s))
            for cam, dc in cameras.items()}
    return record_in_parallel(jobs, {cam: trial.kinect(cam) for cam in cameras}, 1, bar.update, pool=pool)


@dataclass
class _Studio:
    """One session's fixed setup: the subject, the cameras on their clocks, the garment."""

    session: Session
    subject: Subject
    cameras: dict[str, DepthCamera]
    clocks: dict[str, CameraClock]  # at session time 0
    host_offset0_s: float
    garment: Garment
    surface: BodySurface
    ir: IrRayCaster

    def clocks_at(self, t0_s: float) -> dict[str, CameraClock]:
        """Each camera's clock for a recording starting at t0_s on the session timeline."""
        return {cam: replace(c, offset_s=c.offset_s + (1.0 + c.drift_ppm * 1e-6) * t0_s)
                for cam, c in self.clocks.items()}


def _build_studio(out: str | Path, config: SimulationConfig, subject: Subject, s_cameras) -> _Studio:
    """Step 1: draw the camera placement and clocks; create the session with
    truth/extrinsics.json; build the subject's body surface and the IR ray caster."""
    from gtcapture.sim.kinect import CameraClock, kinect_intrinsics, place_cameras, studio_cameras
    from gtcapture.sim.sensor_effects import default_effects

    rng_cam = np.random.default_rng(s_cameras)
    intr = kinect_intrinsics(config.kinect)
    T_world_cam = place_cameras(2, rng=rng_cam)
    # Each device's own errors from a child seed: the placement and clocks stay as they were.
    effects = default_effects(config.kinect, intr).with_on(*config.effects_on).without(*config.effects_off)
    cameras = studio_cameras(T_world_cam, config.kinect, rng=np.random.default_rng(s_cameras.spawn(1)[0]),
                             effects=effects)
    clocks = {cam: CameraClock.random(rng_cam) for cam in cameras}
    host_offset0_s = float(rng_cam.uniform(1.0e4, 1.0e5))
    garment = load_garment()
    session = Session.create(out, {cam: intr for cam in cameras}, garment="fusion/garment.json",
                             extra={"simulated": {"seed": config.seed, "motion": str(config.motion),
                                                  "kinect": config.kinect, "depth": config.depth,
                                                  "subject": subject.to_dict()}})
    atomic.write_json(session.truth_dir / "extrinsics.json", {"cameras": extrinsics_to_json(T_world_cam)},
                      overwrite=False)
    surface = BodySurface.build(subject.dims, girth_scale=subject.girth_scale)
    return _Studio(session, subject, cameras, clocks, host_offset0_s, garment, surface,
                   IrRayCaster(surface, garment, subject.dims))


def _record_calibration(studio: _Studio, config: SimulationConfig, rng_board: np.random.Generator,
                        recordings: dict, pool, bar) -> float:
    """Step 2: the whiteboard recording (in the session's render pool, None = in this process)
    and the empty-room frames at the start of the session timeline; adds them to `recordings`
    and returns the timeline (s) after them."""
    from gtcapture.sim.board import simulate_background, simulate_board_recording

    timeline_s = 0.0
    bar.set_description("board")
    bar.total = len(studio.cameras) * int(30.0 * config.board_poses * 2.0)  # ≈ 1 s hold + 1 s move per pose
    bar.refresh()
    t0 = time.perf_counter()
    board = simulate_board_recording(studio.session, studio.cameras, rng_board, n_poses=config.board_poses,
                                     clocks=studio.clocks_at(timeline_s),
                                     host_offset_s=studio.host_offset0_s + timeline_s, progress=bar.update,
                                     pool=pool)
    recordings["board"] = {"t_start_s": timeline_s, "duration_s": board["duration_s"],
                           "wall_time_s": time.perf_counter() - t0}
    timeline_s += board["duration_s"] + PAUSE_BETWEEN_RECORDINGS_S
    bar.set_description("background")
    simulate_background(studio.session, studio.cameras, rng_board, n_frames=config.background_frames,
                        clocks=studio.clocks_at(timeline_s), host_offset_s=studio.host_offset0_s + timeline_s)
    recordings["background"] = {"t_start_s": timeline_s}
    return timeline_s + config.background_frames / 30.0 + PAUSE_BETWEEN_RECORDINGS_S


def _motion_name(config: SimulationConfig) -> str:
    """The motion's name in trial ids and trial.json: a motion type, or the BVH file's stem."""
    return config.motion if config.motion in MOTION_TYPES else Path(config.motion).stem


def _simulate_trial(studio: _Studio, config: SimulationConfig, trial_id: str, repetition: int, trial_seeds,
                    motion: Motion, timeline_s: float, pool, bar) -> dict:
    """Step 3: one trial of `motion` starting at timeline_s: garment sensors, truth/<trial_id>/,
    the UDP capture and (config.depth) both cameras' depth, rendered in the session's render
    pool (None = in this process).  trial_seeds : the trial's four SeedSequences (motion,
    garment, packets, rendering).  Returns its recordings entry."""
    _, s_garment, s_packets, s_render = trial_seeds
    r_garment, r_packets = (np.random.default_rng(s) for s in (s_garment, s_packets))
    motion_name = _motion_name(config)
    bar.set_description(f"{trial_id} IMU")
    t0 = time.perf_counter()
    timing = {}
    truth = simulate_garment(motion, studio.garment, r_garment, displacement=config.displacement,
                             truth_rate_hz=TRUTH_RATE_HZ, ir_distance=studio.ir)
    timing["motion_imu"] = time.perf_counter() - t0
    host_offset_s = studio.host_offset0_s + timeline_s
    rates = dict(studio.garment.rates_hz, kinect=30.0, truth=TRUTH_RATE_HZ)
    trial = studio.session.create_trial(trial_id, subject=studio.subject.name, motion=motion_name,
                                        repetition=repetition,
                                        repetitions=getattr(motion, "meta", {}).get("repetitions"),
                                        speed=config.speed, seconds=motion.duration_s,
                                        t_start_host_s=host_offset_s, rates=rates, simulated=True)
    tdir = studio.session.truth_dir / trial_id
    write_truth(tdir, motion, truth)
    timing["truth"] = time.perf_counter() - t0 - timing["motion_imu"]
    bar.set_description(f"{trial_id} packets")
    cpu_truth = write_capture(truth.samples, studio.garment, trial.packets_path, rng=r_packets,
                              host_offset_s=host_offset_s)
    cam_truth = {}
    timing["packets"] = time.perf_counter() - t0 - timing["motion_imu"] - timing["truth"]
    if config.depth:
        bar.set_description(f"{trial_id} depth")
        bar.total = (bar.total or 0) + int(np.ceil(motion.duration_s * 30.0)) * len(studio.cameras)
        bar.refresh()
        rngs = dict(zip(studio.cameras, (np.random.default_rng(s) for s in s_render.spawn(len(studio.cameras)))))
        cam_truth = _render_trial(trial, studio.cameras, studio.clocks_at(timeline_s), motion, studio.surface, rngs,
                                  host_offset_s, pool, bar)
        timing["depth"] = time.perf_counter() - t0 - sum(timing.values())
    _write_json(tdir / "clocks.json", {"host_offset_s": host_offset_s, "t_start_session_s": timeline_s,
                                       "cameras": cam_truth, "cpus": cpu_truth})
    return {"t_start_s": timeline_s, "duration_s": motion.duration_s, "wall_time_s": timing}


def simulate_session(out: str | Path, config: SimulationConfig, *, progress: bool = True) -> Session:
    """Write a whole simulated session to `out` (a new directory); returns the Session.

    Steps: the studio (`_build_studio`), the calibration recordings (`_record_calibration`,
    with config.depth), every trial (`_simulate_trial`), then truth/session.json."""
    config.validate()
    if (Path(out) / "session.json").exists():
        raise InputError("already holds a session; choose a new directory", source=str(out))
    s_subject, s_cameras, s_board, s_trials = np.random.SeedSequence(config.seed).spawn(4)
    subject = Subject.random(np.random.default_rng(s_subject))
    # every trial's motion first: a motion that cannot be made (a BVH no joint map fits, a trial
    # too short) is refused before anything is written or rendered
    trial_seeds = [s_trial.spawn(4) for s_trial in s_trials.spawn(config.trials)]
    motions = [make_motion(config, subject.dims, np.random.default_rng(s_motion)) for s_motion, *_ in trial_seeds]
    studio = _build_studio(out, config, subject, s_cameras)
    bar = tqdm(total=0, unit="frame", desc="simulate", disable=not progress, dynamic_ncols=True)
    recordings: dict = {}
    timeline_s = 0.0
    pool = None
    if config.depth:
        from gtcapture.sim.kinect import render_pool

        pool = render_pool(config.workers)  # one for every recording: a new process takes seconds to start
    with pool or nullcontext():
        if config.depth:
            timeline_s = _record_calibration(studio, config, np.random.default_rng(s_board), recordings, pool, bar)
        motion_name = _motion_name(config)
        for i, (seeds, motion) in enumerate(zip(trial_seeds, motions)):
            trial_id = f"{motion_name}-{i + 1:02d}"
            recordings[trial_id] = _simulate_trial(studio, config, trial_id, i + 1, seeds, motion, timeline_s, pool,
                                                   bar)
            timeline_s += recordings[trial_id]["duration_s"] + PAUSE_BETWEEN_RECORDINGS_S
    bar.close()
    _write_json(studio.session.truth_dir / "session.json", {
        "host_offset_s": studio.host_offset0_s, "cameras": {cam: c.to_dict() for cam, c in studio.clocks.items()},
        "devices": {cam: dc.device.to_dict() for cam, dc in studio.cameras.items()},
        "sensor_effects": list(next(iter(studio.cameras.values())).effects.enabled),
        "recordings": recordings, "subject": studio.subject.to_dict(),
        "config": {k: v for k, v in asdict(config).items() if k != "displacement"},
        "displacement": asdict(config.displacement)})
    return studio.session
