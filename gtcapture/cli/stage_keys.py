"""The batch's stages and their keys: a stage reruns exactly when its key changes.

A stage's key (gtcapture.content_hash.stage_key) is built from its parts:
- ``inputs``: {path inside the session: digest} of the files it reads — packets.bin, the Kinect
  streams, calibration.json, the background recordings, the simulator's truth.  A file that an
  earlier stage writes (imu.npz, joint_angles.csv, gt/skeleton.bvh, …) enters as
  ``"key:<that stage's key>"``: the key it is made with, or will be made with when that stage
  runs in the same batch;
- ``trial``: the fields of trial.json the stage reads (subject, motion, start time);
- ``settings``: every option of the stage's command (defaults included, read from its parser),
  and the batch's own settings of it (the fit's chunking);
- ``code``: gtcapture's version, a digest of the source of every project module the stage's
  command imports (followed through imports), and the versions of the libraries it computes with.

trial.json's provenance holds, for each output, the key and parts it was made with and its digest
("key", "key_parts", "sha256"), beside what the stage itself records (stage, settings, version,
time).  A stage is current when every output's recorded key equals the stage's key and the
output's content still has its recorded digest.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.metadata
import importlib.util
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import gtcapture
from gtcapture import atomic
from gtcapture.content_hash import DigestCache, changed_parts, stage_key
from gtcapture.layout import Trial

PROJECT_PACKAGES = ("gtcapture", "calibration", "fusion", "eval")


@cache
def _module_file(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except ModuleNotFoundError:  # "package.module.name": a name inside a module
        return None
    return Path(spec.origin) if spec is not None and spec.origin and spec.origin.endswith(".py") else None


def _imported_modules(name: str, path: Path) -> set[str]:
    """Project modules named by the import statements of one module's source."""
    out = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return {m for m in out if m.split(".")[0] in PROJECT_PACKAGES and _module_file(m) is not None}


@cache
def code_digest(roots: tuple[str, ...]) -> str:
    """SHA-256 over (module, source digest) of the project modules reachable by imports from
    `roots` (module names), the roots included."""
    seen, todo = {}, list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        seen[name] = hashlib.sha256(path.read_bytes()).hexdigest()
        todo += sorted(_imported_modules(name, path) - set(seen))
    return hashlib.sha256(json.dumps(sorted(seen.items())).encode()).hexdigest()


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


def command_settings(argv: list[str]) -> dict:
    """The options (defaults included) of a gtcapture command line, from its parser; the
    positional trial/session path and the parser's bookkeeping are left out."""
    from gtcapture.cli import build_parser

    args = vars(build_parser(argv).parse_args(argv))
    return {k: v for k, v in sorted(args.items()) if k not in ("func", "command", "trial", "path")}


@dataclass(frozen=True)
class Stage:
    """One stage of a trial's regeneration.

    inputs(trial, options) -> {name: path} of files or directories it reads that no stage writes;
    made_inputs(trial) -> {name: (stage, path)} of files written by an earlier stage;
    outputs(trial, options) -> the paths it records; argv(trial, options) -> its gtcapture command
    line (the fit's gives the settings its chunks run with); trial_fields: trial.json fields it reads;
    code: modules whose imports are its code; libraries: distributions it computes with.
    """

    name: str
    inputs: Callable[[Trial, dict], dict[str, Path]]
    made_inputs: Callable[[Trial], dict[str, tuple[str, Path]]]
    outputs: Callable[[Trial, dict], list[Path]]
    argv: Callable[[Trial, dict], list[str]]
    code: tuple[str, ...]
    libraries: tuple[str, ...] = ("numpy", "scipy")
    trial_fields: tuple[str, ...] = ()
    applies: Callable[[Trial], bool] = lambda trial: True
    batch_settings: tuple[str, ...] = field(default=())


def has_depth(trial: Trial) -> bool:
    return all(trial.kinect(cam).frames_path.is_file() for cam in trial.session.camera_names)


def _fit_inputs(t: Trial, o: dict) -> dict[str, Path]:
    s = t.session
    out = {"calibration.json": s.calibration_path}
    subject = t.meta.get("subject")
    if o["model"] == "capsules-v2" and subject and s.subject_path(subject).is_file():  # the stored shape
        out[f"subjects/{subject}.json"] = s.subject_path(subject)
    for cam in s.camera_names:
        out[f"kinect/{cam}"] = t.kinect(cam).path
        if s.background(cam).frames_path.is_file():
            out[f"background/{cam}"] = s.background(cam).path
    return out


def _truth_bvh(t: Trial) -> Path:
    return t.session.truth_dir / t.trial_id / "motion.bvh"


def _evaluate_inputs(t: Trial, o: dict) -> dict[str, Path]:
    s = t.session
    out = {}
    if not has_depth(t) and _truth_bvh(t).is_file():
        out["truth/motion.bvh"] = _truth_bvh(t)
    if s.calibration_path.is_file():  # the recording's point clouds
        out["calibration.json"] = s.calibration_path
    elif (s.truth_dir / "extrinsics.json").is_file():
        out["truth/extrinsics.json"] = s.truth_dir / "extrinsics.json"
    if has_depth(t):
        out.update({f"kinect/{cam}": t.kinect(cam).path for cam in s.camera_names})
    return out


def _evaluate_made(t: Trial) -> dict[str, tuple[str, Path]]:
    out = {"wearable/joint_angles.csv": ("fuse", t.joint_angles_path),
           "wearable/orientations.npz": ("fuse", t.orientations_path)}
    if has_depth(t):
        out["gt/skeleton.bvh"] = ("fit", t.skeleton_path)
        out["gt/confidence.csv"] = ("fit", t.confidence_path)
    return out


STAGES: tuple[Stage, ...] = (
    Stage("ingest", lambda t, o: {"wearable/packets.bin": t.packets_path}, lambda t: {},
          lambda t, o: [t.imu_path, t.ingest_report_path], lambda t, o: ["ingest", str(t.path)],
          code=("gtcapture.cli.wearable",), applies=lambda t: t.packets_path.is_file()),
    Stage("fuse", lambda t, o: {}, lambda t: {"wearable/imu.npz": ("ingest", t.imu_path)},
          lambda t, o: [t.orientations_path, t.joint_angles_path], lambda t, o: ["fuse", str(t.path)],
          code=("gtcapture.cli.fuse",), libraries=("numpy", "scipy", "numba")),
    Stage("fit", _fit_inputs, lambda t: {}, lambda t, o: [t.skeleton_path, t.confidence_path],
          # the batch fits in chunks (gtcapture.cli.chunked_fit) with the options of this command line
          lambda t, o: ["fit", str(t.path), "--model", o["model"]],
          code=("gtcapture.cli.fit", "gtcapture.cli.chunked_fit"),
          libraries=("numpy", "scipy", "open3d", "opencv-python-headless"), trial_fields=("subject",),
          applies=has_depth, batch_settings=("chunk_frames", "overlap_frames")),
    Stage("evaluate", _evaluate_inputs, _evaluate_made,
          lambda t, o: [t.report_path, t.eval_dir / "per_joint.csv"] + ([] if o["no_rrd"] else [t.rrd_path]),
          lambda t, o: ["evaluate", str(t.path)] + (["--no-rrd"] if o["no_rrd"] else []),
          code=("gtcapture.cli.evaluate",), libraries=("numpy", "scipy", "matplotlib", "rerun-sdk"),
          trial_fields=("motion", "t_start_host_s")),
)
STAGE_NAMES = tuple(s.name for s in STAGES)


@dataclass(frozen=True)
class StagePlan:
    """A stage of one trial: its key and parts, whether it runs and why (a sentence); options:
    the batch's settings it was planned with."""

    stage: Stage
    trial: Trial
    options: dict
    key: str
    parts: dict
    runs: bool
    reason: str


def recorded(trial: Trial) -> dict:
    """trial.json's provenance: {output path inside the trial: entry}."""
    return trial.meta.get("provenance", {})


def _rel(trial: Trial, path: Path) -> str:
    return Path(path).resolve().relative_to(trial.path.resolve()).as_posix()


def plan_trial(trial: Trial, options: dict, cache: DigestCache, selected: tuple[str, ...] = STAGE_NAMES,
               force: bool = False) -> list[StagePlan]:
    """Keys of every stage that applies to the trial, in order, and which of the `selected`
    stages run: those whose key differs from the recorded one or whose outputs were lost or
    changed (all selected ones with `force`).  options: the batch's settings (no_rrd, model,
    chunk_frames, overlap_frames)."""
    provenance = recorded(trial)
    meta = trial.meta
    plans: dict[str, StagePlan] = {}
    for stage in STAGES:
        if not stage.applies(trial):
            continue
        inputs = {name: cache.digest(p) for name, p in stage.inputs(trial, options).items()}
        for name, (producer, path) in stage.made_inputs(trial).items():
            if producer in plans and plans[producer].runs:
                inputs[name] = f"key:{plans[producer].key}"
            elif "key" in provenance.get(_rel(trial, path), {}):
                inputs[name] = f"key:{provenance[_rel(trial, path)]['key']}"
            else:  # made outside the batch (or by an older version of it): its content
                inputs[name] = cache.digest(path)
        settings = command_settings(stage.argv(trial, options))
        settings.update({k: options[k] for k in stage.batch_settings})
        parts = {"inputs": inputs, "trial": {k: meta.get(k) for k in stage.trial_fields}, "settings": settings,
                 "code": {"gtcapture": gtcapture.__version__, "source": code_digest(stage.code),
                          "libraries": {d: _version(d) for d in stage.libraries}}}
        key = stage_key(parts)
        reason = _stale(trial, stage, options, key, parts, provenance, cache)
        if force and reason is None:
            reason = "forced"
        runs = reason is not None and stage.name in selected
        plans[stage.name] = StagePlan(stage, trial, options, key, parts, runs, reason or "current")
    return list(plans.values())


def _stale(trial: Trial, stage: Stage, options: dict, key: str, parts: dict, provenance: dict,
           cache: DigestCache) -> str | None:
    """Why the stage must run (None when it is current)."""
    outputs = stage.outputs(trial, options)
    entries = [provenance.get(_rel(trial, p), {}) for p in outputs]
    if not any("key" in e for e in entries):
        return "never run by the batch"
    for path, entry in zip(outputs, entries):
        if entry.get("key") != key:
            changed = changed_parts(entry.get("key_parts"), parts)
            return "changed: " + ", ".join(changed) if changed else "key changed"
    for path, entry in zip(outputs, entries):
        digest = cache.digest(path)
        if digest == "missing":
            return f"output {_rel(trial, path)} missing"
        if digest != entry.get("sha256"):
            return f"output {_rel(trial, path)} changed since it was written"
    return None


def record_key(trial: Trial, outputs: list[Path], key: str, parts: dict, digests: dict[str, str]) -> None:
    """Add key, parts and digest to the provenance entries of `outputs` (written just before by
    Trial.record_outputs); trial.json is rewritten atomically."""
    meta = trial.meta
    provenance = meta.setdefault("provenance", {})
    for path in outputs:
        rel = _rel(trial, path)
        provenance[rel] = {**provenance.get(rel, {}), "key": key, "key_parts": parts, "sha256": digests[rel]}
    atomic.write_json(trial.path / "trial.json", meta)
