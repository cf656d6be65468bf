"""The batch's dataset manifest and the comparison of two regenerations.

Every batch run writes SESSION/batch/manifest-<UTC time>.json (of the first session given; the
path can be chosen) holding, per trial ("<session dir name>/<trial id>"): each stage's key, code
versions and settings, the fit's confidence summary, the trial's Table III row (mean error per
joint, degrees) and the digest of its gt/skeleton.bvh.  A copy of every skeleton.bvh a manifest
names is kept, gzipped, in SESSION/batch/objects/<sha256>.bvh.gz, so a later regeneration can be
compared with it after it has replaced gt/skeleton.bvh (`diff_manifests`).
"""

from __future__ import annotations

import gzip
import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

import gtcapture
from eval.evaluate import GroundTruth
from eval.report import JOINT_LABELS, trial_joint_means
from gtcapture import atomic
from gtcapture.bvh_parse import parse_bvh
from gtcapture.cli.stage_keys import StagePlan, recorded
from gtcapture.content_hash import file_digest
from gtcapture.errors import FormatError, InputError
from gtcapture.layout import Session, Trial
from gtcapture.stage_files import read_confidence_csv

MANIFEST_FORMAT = "gtcapture-batch-manifest"
MANIFEST_VERSION = 1


def trial_name(trial: Trial) -> str:
    return f"{trial.session.path.resolve().name}/{trial.trial_id}"


def objects_dir(session: Session) -> Path:
    return session.path / "batch" / "objects"


def _confidence_summary(trial: Trial) -> dict | None:
    if not trial.confidence_path.is_file():
        return None
    c = read_confidence_csv(trial.confidence_path)
    entry = recorded(trial).get("gt/skeleton.bvh", {}).get("settings", {})
    return {"frames": int(len(c["t_host_s"])),
            "mean_residual_mm": float(np.nanmean(c["mean_residual_mm"])),
            "mean_inlier_fraction": float(np.nanmean(c["inlier_fraction"])),
            "min_inlier_fraction": float(np.nanmin(c["inlier_fraction"])),
            "seam_mm": entry.get("seam_mm")}


def _keep_skeleton(trial: Trial) -> dict | None:
    if not trial.skeleton_path.is_file():
        return None
    digest = file_digest(trial.skeleton_path)
    obj = objects_dir(trial.session) / f"{digest}.bvh.gz"
    if not obj.is_file():
        atomic.write_bytes(obj, gzip.compress(trial.skeleton_path.read_bytes(), mtime=0))
    return {"sha256": digest, "object": obj.resolve().as_posix()}


def trial_entry(trial: Trial, plans: list[StagePlan], failure: str | None) -> dict:
    """The manifest's entry of one trial, after the batch has run."""
    per_joint = trial.eval_dir / "per_joint.csv"
    row = None
    if per_joint.is_file():
        row = {label: (None if not np.isfinite(v) else round(float(v), 4))
               for label, v in zip(JOINT_LABELS, trial_joint_means(per_joint))}
    return {
        "session": trial.session.path.resolve().as_posix(),
        "session_created_utc": trial.session.meta.get("created_utc"),
        "trial_id": trial.trial_id,
        "motion": trial.meta.get("motion"),
        "stages": {p.stage.name: {"key": p.key, "ran": p.runs, "reason": p.reason, "code": p.parts["code"],
                                  "settings": p.parts["settings"]} for p in plans},
        "failed": failure,
        "fit_confidence": _confidence_summary(trial),
        "table_iii_row_deg": row,
        "ground_truth": _keep_skeleton(trial),
    }


def write_manifest(path: Path, entries: dict[str, dict], *, options: dict, timeline: dict) -> Path:
    """Write a new manifest (never over an existing one); options: the batch's command-line
    options; timeline: the run's (gtcapture.cli.batch_timeline.Timeline.as_dict)."""
    return atomic.write_json(path, {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "software_version": gtcapture.__version__,
        "utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "options": options, "trials": entries,
        "timeline": timeline}, overwrite=False)


def default_manifest_path(session: Session) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    return session.path / "batch" / f"manifest-{stamp}.json"


def read_manifest(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError("no such manifest", source=str(path))
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise FormatError(f"manifest is not valid JSON ({e.msg})", source=str(path), line=e.lineno) from e
    if data.get("format") != MANIFEST_FORMAT or not isinstance(data.get("trials"), dict):
        raise FormatError(f'not a batch manifest (expected "format": "{MANIFEST_FORMAT}" and a "trials" object)',
                          source=str(path))
    return data


def _ground_truth(obj: Path) -> GroundTruth:
    if not obj.is_file():
        raise InputError("the manifest's skeleton copy is missing", source=str(obj))
    return GroundTruth.from_bvh(parse_bvh(gzip.decompress(obj.read_bytes()).decode("utf-8"), str(obj)), 0.0)


def skeleton_change(old: GroundTruth, new: GroundTruth) -> dict:
    """How far ground truth moved: over the frames both have, the mean and max distance of
    every joint, mm, and the mean and max geodesic change of the 12 joint angles, degrees."""
    n = min(len(old.t_s), len(new.t_s))
    d_mm = 1000 * np.linalg.norm(new.positions_m[:n] - old.positions_m[:n], axis=-1)
    q_old, q_new = old.q_joints[:n].reshape(-1, 4), new.q_joints[:n].reshape(-1, 4)
    ok = np.isfinite(q_old).all(axis=1) & np.isfinite(q_new).all(axis=1)
    angle_deg = np.degrees((Rotation.from_quat(q_old[ok]).inv() * Rotation.from_quat(q_new[ok])).magnitude())
    return {"frames": int(n), "frames_old": int(len(old.t_s)), "frames_new": int(len(new.t_s)),
            "mean_joint_position_change_mm": float(d_mm.mean()), "max_joint_position_change_mm": float(d_mm.max()),
            "mean_joint_angle_change_deg": float(angle_deg.mean()) if len(angle_deg) else float("nan"),
            "max_joint_angle_change_deg": float(angle_deg.max()) if len(angle_deg) else float("nan")}


def _by_identity(manifest: dict) -> dict[tuple, tuple[str, dict]]:
    """{(session creation time, trial id): (name, entry)}: a trial keeps its identity when its
    session is copied or moved (a new fitter is best tried on a copy)."""
    return {(e.get("session_created_utc"), e["trial_id"]): (name, e) for name, e in manifest["trials"].items()}


def diff_manifests(old: dict, new: dict) -> dict[str, dict]:
    """Per trial of either manifest (by the new manifest's name when it has the trial): "status"
    (unchanged, moved, new, gone, no ground truth…) and, for a moved ground truth,
    `skeleton_change` of the old against the new gt/skeleton.bvh and the change of its Table III
    row (degrees per joint).  Trials are matched by session creation time and trial id."""
    old_by, new_by = _by_identity(old), _by_identity(new)
    out = {}
    for ident in sorted(set(old_by) | set(new_by), key=lambda i: (new_by.get(i) or old_by[i])[0]):
        name = (new_by.get(ident) or old_by[ident])[0]
        a, b = old_by.get(ident, (None, None))[1], new_by.get(ident, (None, None))[1]
        if a is None or b is None:
            out[name] = {"status": "new" if a is None else "gone"}
            continue
        ga, gb = a.get("ground_truth"), b.get("ground_truth")
        if ga is None or gb is None:
            out[name] = {"status": "no ground truth" if ga is None and gb is None else
                         ("ground truth added" if ga is None else "ground truth removed")}
            continue
        if ga["sha256"] == gb["sha256"]:
            out[name] = {"status": "unchanged"}
            continue
        entry = {"status": "moved", **skeleton_change(_ground_truth(Path(ga["object"])),
                                                       _ground_truth(Path(gb["object"])))}
        ra, rb = a.get("table_iii_row_deg"), b.get("table_iii_row_deg")
        if ra and rb:
            entry["table_iii_change_deg"] = {j: None if ra[j] is None or rb[j] is None else round(rb[j] - ra[j], 4)
                                             for j in rb}
        out[name] = entry
    return out
