"""gtcapture batch: stage keys, Dask runs (a LocalCluster; a `dask scheduler` with two `dask worker`
processes), kill -9 of the batch and of a worker, failures, the manifest and its diff.

One small simulated dataset (2 trials × 4 s, no depth, so the fit does not apply) is shared by
the tests; each runs on its own copy and compares the outputs' digests with a single-process run
of the stage commands."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gtcapture.cli import main
from gtcapture.cli.manifest import diff_manifests
from gtcapture.content_hash import DigestCache, changed_parts, file_digest, stage_key

ROOT = Path(__file__).resolve().parents[1]
OUTPUTS = ("wearable/imu.npz", "wearable/ingest_report.json", "wearable/orientations.npz",
           "wearable/joint_angles.csv", "eval/per_joint.csv", "eval/report.md", "eval/profile.csv")


TRIALS = ("arm-swing-01", "arm-swing-02")


def output_digests(session: Path) -> dict[str, str]:
    return {f"{t}/{rel}": file_digest(session / "trials" / t / rel) for t in TRIALS for rel in OUTPUTS}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """(session, digests of a single-process run of ingest, fuse, evaluate on every trial)."""
    base = tmp_path_factory.mktemp("batch")
    session = base / "s"
    assert main(["simulate", str(session), "--motion", "arm-swing", "--seconds", "4", "--trials", "2",
                 "--no-depth", "--quiet", "--seed", "5"]) == 0
    reference = base / "reference"
    shutil.copytree(session, reference)
    for trial in sorted((reference / "trials").iterdir()):
        for argv in (["ingest", str(trial)], ["fuse", str(trial)], ["evaluate", str(trial), "--no-rrd"]):
            assert main(argv) == 0
    return session, output_digests(reference)


def copy_session(src: Path, dst: Path) -> Path:
    """A copy as rsync without -t makes it: new inodes and mtimes."""
    shutil.copytree(src, dst, copy_function=shutil.copy)
    return dst


def python_env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def recorded_keys(session: Path) -> int:
    return sum("key" in e for t in (session / "trials").iterdir()
               for e in json.loads((t / "trial.json").read_text()).get("provenance", {}).values())


# -- content digests and keys ---------------------------------------------------------------

def test_npz_digest_is_of_the_arrays_not_the_container(tmp_path):
    a = {"t_s": np.arange(5.0), "q": np.ones((5, 4), dtype=np.float32)}
    np.savez(tmp_path / "a.npz", **a)
    np.savez_compressed(tmp_path / "b.npz", **a)
    assert (tmp_path / "a.npz").read_bytes() != (tmp_path / "b.npz").read_bytes()
    assert file_digest(tmp_path / "a.npz") == file_digest(tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", t_s=np.arange(5.0), q=np.ones((5, 4)))  # float64 now
    assert file_digest(tmp_path / "c.npz") != file_digest(tmp_path / "a.npz")


def test_digest_cache_rereads_only_what_changed(tmp_path, monkeypatch):
    import gtcapture.content_hash as ch

    stream = tmp_path / "cam0"
    (stream / "depth").mkdir(parents=True)
    for i in range(3):
        (stream / "depth" / f"{i:06d}.png").write_bytes(bytes([i]) * 100)
    reads = []
    monkeypatch.setattr(ch, "file_digest", lambda p: reads.append(Path(p).name) or file_digest(p))
    cache = DigestCache(tmp_path, tmp_path / "cache.json")
    first = cache.digest(stream)
    assert len(reads) == 3
    cache.save()
    again = DigestCache(tmp_path, tmp_path / "cache.json")  # a new run reads the saved cache
    assert again.digest(stream) == first and len(reads) == 3
    (stream / "depth" / "000001.png").write_bytes(b"x" * 100)  # same size, new content and mtime
    changed = again.digest(stream)
    assert changed != first and reads[3:] == ["000001.png"]
    assert again.digest(tmp_path / "absent") == "missing"


def test_stage_key_and_changed_parts():
    parts = {"inputs": {"calibration.json": "a"}, "settings": {"beta": 0.1}, "code": {"source": "c"}}
    moved = {**parts, "inputs": {"calibration.json": "b"}}
    assert stage_key(parts) == stage_key(json.loads(json.dumps(parts)))
    assert stage_key(parts) != stage_key(moved)
    assert changed_parts(parts, moved) == ["inputs.calibration.json"]
    assert changed_parts(None, {"x": 1}) == ["x"]


def test_keys_follow_the_calibration_the_subject_and_the_outputs(dataset, tmp_path):
    """Planning only: a trial given depth streams and a calibration, every stage's outputs
    recorded as made with its key; then the changes that motivate a regeneration."""
    from gtcapture.cli.stage_keys import plan_trial, record_key
    from gtcapture.layout import Session

    session, _ = dataset
    out = copy_session(session, tmp_path / "s")
    shutil.copy(out / "truth" / "extrinsics.json", out / "calibration.json")
    s = Session.open(out)
    trial = s.trial("arm-swing-01")
    for cam in s.camera_names:
        stream = trial.kinect(cam)
        intr = s.intrinsics(cam)
        stream.write_frame(0, np.full((intr.height, intr.width), 2000, np.uint16), 0.0, 0.0)
        stream.close()
    options = {"no_rrd": True, "model": "capsules-v2", "chunk_frames": 300, "overlap_frames": 30}
    cache = DigestCache(out)

    def plan():
        return {p.stage.name: p for p in plan_trial(trial, options, cache)}

    for p in plan().values():  # pretend every stage ran
        outputs = p.stage.outputs(trial, options)
        for path in outputs:
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.suffix == ".npz":
                np.savez(path, stage=np.array(p.stage.name))
            else:
                path.write_text(p.stage.name)
        record_key(trial, outputs, p.key, p.parts,
                   {path.relative_to(trial.path).as_posix(): file_digest(path) for path in outputs})
    assert {n: p.reason for n, p in plan().items()} == dict.fromkeys(("ingest", "fuse", "fit", "evaluate"), "current")

    calibration = json.loads((out / "calibration.json").read_text())
    calibration["cameras"]["cam1"]["T_world_cam"][0][3] += 0.001  # `gtcapture calibrate --force`: 1 mm
    (out / "calibration.json").write_text(json.dumps(calibration))
    plans = plan()
    assert not plans["ingest"].runs and not plans["fuse"].runs
    assert plans["fit"].reason == "changed: inputs.calibration.json"
    assert plans["evaluate"].reason == ("changed: inputs.calibration.json, inputs.gt/confidence.csv, "
                                        "inputs.gt/skeleton.bvh")

    # the subject's stored shape is an input of the capsules-v2 fit, not of the v1 baseline
    from gtcapture.layout import write_subject_shape

    write_subject_shape(s.subject_path(trial.meta["subject"]), 1.7, {}, 1.0, source={"trial": "x"})
    stored = f"inputs.subjects/{trial.meta['subject']}.json"
    assert plan()["fit"].reason == f"changed: inputs.calibration.json, {stored}"
    v1 = {p.stage.name: p for p in plan_trial(trial, {**options, "model": "capsules-v1"}, cache)}
    assert v1["fit"].reason == "changed: inputs.calibration.json, settings.model"
    s.subject_path(trial.meta["subject"]).unlink()

    meta = json.loads((trial.path / "trial.json").read_text())
    (trial.path / "trial.json").write_text(json.dumps({**meta, "subject": "another"}))
    assert "trial.subject" in plan()["fit"].reason
    (trial.path / "wearable" / "orientations.npz").write_text("edited")
    assert plan()["fuse"].reason == "output wearable/orientations.npz changed since it was written"


# -- runs on Dask -----------------------------------------------------------------------------

def test_local_cluster_matches_single_process_then_keys_decide(dataset, tmp_path, capsys):
    session, reference = dataset
    out = copy_session(session, tmp_path / "s")
    assert main(["batch", str(out), "--workers", "2", "--no-rrd", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "Dask dashboard http" in err
    assert "6 stage runs, 0 up to date, 2 not applicable, 0 failed" in err
    assert output_digests(out) == reference
    trial = json.loads((out / "trials" / "arm-swing-01" / "trial.json").read_text())
    entry = trial["provenance"]["wearable/joint_angles.csv"]
    assert entry["stage"] == "fuse" and entry["sha256"] == reference["arm-swing-01/wearable/joint_angles.csv"]
    assert entry["key"] == stage_key(entry["key_parts"])
    assert entry["key_parts"]["inputs"]["wearable/imu.npz"] == \
        "key:" + trial["provenance"]["wearable/imu.npz"]["key"]
    table = (out / "eval" / "table_iii.md").read_text()
    assert "| arm-swing | 2 |" in table and " ± " in table
    manifests = sorted((out / "batch").glob("manifest-*.json"))
    m = json.loads(manifests[-1].read_text())
    assert set(m["trials"]["s/arm-swing-01"]["stages"]) == {"ingest", "fuse", "evaluate"}
    for e in m["trials"]["s/arm-swing-01"]["stages"].values():  # wall and CPU seconds of each stage
        assert e["seconds"] > 0 and 0 < e["cpu_seconds"] < 4 * e["seconds"]
    assert m["trials"]["s/arm-swing-01"]["table_iii_row_deg"]["Head"] > 0
    # the timeline: the client's phases in order, the cluster up before the first task, every
    # task's run (Dask's task stream) after it and before the client saw the last result
    timeline = m["timeline"]
    client, cluster = timeline["lanes_s"]["client"], timeline["lanes_s"]["cluster"]
    assert list(client) == ["imports", "plan", "waiting for the cluster", "submit", "tasks", "tables",
                            "manifest entries", "cluster close"]
    assert list(client.values()) == sorted(client.values()) and client["imports"] > 0
    cpu = list(timeline["client_cpu_s"].values())
    assert list(timeline["client_cpu_s"]) == list(client) and cpu == sorted(cpu) and cpu[0] > 0
    assert len(timeline["workers_cpu_s"]) == 2 and min(timeline["workers_cpu_s"]) > 0.5  # python, dask, our imports
    assert list(cluster) == ["queued", "cluster start", "warm-up"] and cluster["warm-up"] <= client["waiting for the cluster"]
    tasks = timeline["tasks"]
    assert len(tasks) == 6 and {t["worker"] for t in tasks} <= {0, 1} and {t["status"] for t in tasks} == {"OK"}
    assert {t["key"].split("-")[0] for t in tasks} == {"ingest", "fuse", "evaluate"}
    assert cluster["warm-up"] <= min(t["start_s"] for t in tasks)
    assert all(t["start_s"] < t["stop_s"] for t in tasks) and max(t["stop_s"] for t in tasks) <= client["tasks"]

    moved = copy_session(out, tmp_path / "moved")  # new inodes and mtimes: nothing reruns
    assert main(["batch", str(moved), "--no-rrd", "--dry-run"]) == 0
    assert "0 stage runs would run" in capsys.readouterr().out
    assert main(["batch", str(moved), "--dry-run"]) == 0  # a setting of evaluate changes
    lines = capsys.readouterr().out
    assert "moved/arm-swing-01 evaluate: runs — changed: settings.no_rrd" in lines and "2 stage runs" in lines
    (moved / "trials" / "arm-swing-02" / "wearable" / "imu.npz").unlink()
    assert main(["batch", str(moved), "--no-rrd", "--dry-run"]) == 0
    # ingest redoes its lost output; its key is unchanged, so fuse and evaluate stay current
    assert "moved/arm-swing-02 ingest: runs — output wearable/imu.npz missing" in capsys.readouterr().out
    assert main(["batch", str(moved), "--no-rrd", "--workers", "1", "--quiet"]) == 0
    assert "1 stage runs, 5 up to date" in capsys.readouterr().err
    assert output_digests(moved) == reference


def test_timeline_summary_accounts_for_every_second():
    from gtcapture.cli.batch_timeline import timeline_summary

    timeline = {"lanes_s": {"client": {"imports": 2.0, "plan": 3.5, "tasks": 20.0, "manifest entries": 21.0},
                            "cluster": {"queued": 3.5, "warm-up": 6.0}},
                "client_cpu_s": {"imports": 1.5, "plan": 2.5, "tasks": 3.0, "manifest entries": 3.75},
                "workers_cpu_s": [2.5, 2.25],
                "tasks": [{"worker": 0, "start_s": 6.0, "stop_s": 10.0}, {"worker": 1, "start_s": 7.0, "stop_s": 12.0},
                          {"worker": 0, "start_s": 11.0, "stop_s": 19.5}]}
    s = timeline_summary(timeline, wall_s=22.0)
    assert s["lanes_s"] == {"client": {"imports": 2.0, "plan": 1.5, "tasks": 16.5, "manifest entries": 1.0},
                            "cluster": {"queued": 3.5, "warm-up": 2.5}}
    assert s["client_cpu_s"] == {"imports": 1.5, "plan": 1.0, "tasks": 0.5, "manifest entries": 0.75}
    assert s["workers_cpu_at_warm_up_s"] == [2.5, 2.25]
    assert (s["before_first_task_s"], s["tasks_span_s"], s["after_last_task_s"]) == (6.0, 13.5, 2.5)
    w0, w1 = s["workers"]
    assert (w0["tasks"], w0["busy_s"], w0["idle_s"], w0["idle_before_first_s"], w0["idle_after_last_s"]) == \
        (2, 12.5, 1.0, 0.0, 0.0)
    assert (w1["tasks"], w1["busy_s"], w1["idle_s"], w1["idle_before_first_s"], w1["idle_after_last_s"]) == \
        (1, 5.0, 8.5, 1.0, 7.5)


def test_critical_path_priorities_start_what_holds_up_the_most():
    from gtcapture.cli.batch import stage_priorities

    p = stage_priorities(["ingest", "fuse", "fit", "evaluate"], 600, [110, 130, 130])
    # each stage ahead of its successors; a fit chunk ahead of the evaluate it leads to, after the
    # ingest and fuse whose chain is longer; every evaluate after every other trial's fit work
    assert p["ingest"] > p["fuse"] > p["fit-chunks"] > p["evaluate"] > 0
    longer = stage_priorities(["ingest", "fuse", "fit", "evaluate"], 2250, [130] * 19)
    assert longer["ingest"] > p["ingest"] and longer["evaluate"] > p["evaluate"]
    assert stage_priorities(["evaluate"], 600, []) == {"evaluate": p["evaluate"]}  # the rest current
    no_depth = stage_priorities(["ingest", "fuse", "evaluate"], 120, [])
    assert set(no_depth) == {"ingest", "fuse", "evaluate"} and no_depth["ingest"] > no_depth["evaluate"]


def _wait(predicate, timeout_s: float, what: str):
    t_end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > t_end:
            raise TimeoutError(what)
        time.sleep(0.2)


def test_kill_9_of_the_batch_then_the_rerun_finishes_identically_past_a_failing_trial(dataset, tmp_path, capsys):
    session, reference = dataset
    out = copy_session(session, tmp_path / "s")
    batch = subprocess.Popen([sys.executable, "-m", "gtcapture", "batch", str(out), "--workers", "2", "--no-rrd",
                              "--quiet"], cwd=ROOT, env=python_env(), start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(lambda: recorded_keys(out) > 0 or batch.poll() is not None, 300, "no stage finished")
    finally:
        os.kill(batch.pid, signal.SIGKILL)  # the batch only: its worker processes see it die and exit
        batch.wait()
    _wait(lambda: subprocess.run(["pgrep", "-g", str(batch.pid)], check=False, capture_output=True).returncode != 0, 60,
          "the local cluster's workers outlived the batch")
    done = recorded_keys(out) // 2  # every stage records two outputs
    # a third trial whose capture log is damaged: retried, reported, and the batch goes on
    broken = copy_session(session / "trials" / "arm-swing-02", out / "trials" / "broken-01")
    (broken / "wearable" / "packets.bin").write_bytes(b"not a capture log")
    assert main(["batch", str(out), "--workers", "2", "--no-rrd", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert f"{6 - done + 3} stage runs, {done} up to date, 3 not applicable, 1 failed" in err
    assert f"failed: {broken} [ingest]: FormatError" in err
    assert output_digests(out) == reference


def test_scheduler_and_two_workers_survive_kill_9_of_a_worker(dataset, tmp_path, capsys):
    from distributed import Client

    session, reference = dataset
    out = copy_session(session, tmp_path / "s")
    scheduler_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen(dask + ["--scheduler-file", str(scheduler_file), "--port", "0", "--no-dashboard",
                                      "--host", "127.0.0.1"], cwd=ROOT, env=python_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait(scheduler_file.is_file, 60, "the scheduler did not start")
        worker = [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(scheduler_file),
                  "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
        procs += [subprocess.Popen(worker, cwd=ROOT, env=python_env(), stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL) for _ in range(2)]
        with Client(scheduler_file=str(scheduler_file), timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            address = client.scheduler.address
            batch = subprocess.Popen([sys.executable, "-m", "gtcapture", "batch", str(out), "--scheduler", address,
                                      "--no-rrd", "--quiet"], cwd=ROOT, env=python_env(),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            # kill -9 the worker process (not its nanny) while it runs one of the batch's tasks
            _wait(lambda: any(client.processing().values()) or batch.poll() is not None, 300, "no task started")
            busy = next(addr for addr, keys in client.processing().items() if keys)
            os.kill(client.run(os.getpid, workers=[busy])[busy], signal.SIGKILL)
            _, err = batch.communicate(timeout=600)
        assert batch.returncode == 0, err
        assert "6 stage runs, 0 up to date, 2 not applicable, 0 failed" in err
        assert output_digests(out) == reference
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=60)


# -- audit ------------------------------------------------------------------------------------

def test_diff_of_manifests_measures_how_far_ground_truth_moved(tmp_path):
    import gzip

    from gtcapture.body import JOINT_NAMES, BodyDimensions, tpose_offsets
    from gtcapture.bvh import format_bvh
    from gtcapture.retarget import body_bvh

    dims = BodyDimensions(1.75)
    n = 4
    R = np.tile(np.eye(3), (n, len(JOINT_NAMES), 1, 1))
    root = np.tile([0.0, 1.0, 0.0], (n, 1))
    angle = np.radians(10.0)
    R2 = R.copy()
    R2[:, JOINT_NAMES.index("LForearm")] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                                            [0, 0, 1]]

    def entry(name, root_m, R_local, row):
        obj = tmp_path / f"{name}.bvh.gz"
        obj.write_bytes(gzip.compress(format_bvh(body_bvh(dims, root_m, R_local, 1 / 30)).encode()))
        return {"trial_id": "t1", "session_created_utc": "2026-01-01T00:00:00+00:00", "table_iii_row_deg": row,
                "ground_truth": {"sha256": name, "object": str(obj)}}

    old = {"trials": {"s/t1": entry("a", root, R, {"Head": 5.0})}}
    new = {"trials": {"copy/t1": entry("b", root + [0.0, 0.0, 0.01], R2, {"Head": 4.5})}}  # the session's copy
    assert diff_manifests(old, old) == {"s/t1": {"status": "unchanged"}}
    change = diff_manifests(old, new)["copy/t1"]
    assert change["status"] == "moved" and change["table_iii_change_deg"] == {"Head": -0.5}
    assert change["frames"] == n
    # one of the 12 joint angles turned by 10°
    np.testing.assert_allclose(change["max_joint_angle_change_deg"], 10.0, atol=1e-3)
    np.testing.assert_allclose(change["mean_joint_angle_change_deg"], 10.0 / 12, atol=1e-3)
    # every joint moved 1 cm with the root; the hand also swung about the elbow
    assert change["mean_joint_position_change_mm"] > 10.0 - 1e-6
    forearm_mm = 1000 * np.linalg.norm(tpose_offsets(dims)[0][JOINT_NAMES.index("LHand")])
    assert change["max_joint_position_change_mm"] >= 2 * np.sin(angle / 2) * forearm_mm - 1e-6
