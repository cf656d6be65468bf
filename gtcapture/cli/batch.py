"""`gtcapture batch SESSION...`: regenerate the outputs of whole datasets, on a Dask cluster.

For every trial of every session the stages ingest (packets.bin → imu.npz), fuse
(→ orientations.npz, joint_angles.csv), fit (both Kinects → gt/skeleton.bvh, in overlapping
chunks; only for trials with depth streams) and evaluate (→ eval/, trial.rrd) run as Dask tasks,
then each session's Table III is written.  A stage runs exactly when its key changes: a digest
of its inputs' contents, its settings and its code (docs/batch.md); `--dry-run` lists what would
run and why.  The tasks run on a local cluster of worker processes (`--workers`, default one per
core) or on an existing Dask cluster (`--scheduler tcp://HOST:PORT`).  A failed task is retried
once, then reported with its trial and stage, and the batch goes on; the exit code is 1 if any
trial failed.  Every run writes a manifest; `--diff OLD_MANIFEST` reports how far each trial's
ground truth moved since that run.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Self

from tqdm import tqdm

from eval.report import motion_table_from_reports, write_motion_table_over_trials
from gtcapture import atomic
from gtcapture.cli import batch_tasks, manifest
from gtcapture.cli.batch_timeline import Timeline, process_cpu_s
from gtcapture.cli.chunked_fit import DEFAULT_CHUNK_FRAMES, DEFAULT_OVERLAP_FRAMES, plan_chunks
from gtcapture.cli.fit import MODELS
from gtcapture.cli.stage_keys import STAGE_NAMES, StagePlan, has_depth, plan_trial
from gtcapture.content_hash import DigestCache
from gtcapture.errors import InputError
from gtcapture.layout import Session, Trial


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="regenerate every trial of whole sessions on a Dask cluster, by stage keys",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sessions", nargs="+", type=Path, help="session directories")
    p.add_argument("--stages", default=",".join(STAGE_NAMES),
                   help=f"comma-separated subset (default all: {', '.join(STAGE_NAMES)})")
    p.add_argument("--force", action="store_true", help="rerun the selected stages even where their keys match")
    p.add_argument("--dry-run", action="store_true", help="list what would run and which input changed; run nothing")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this existing Dask cluster instead")
    p.add_argument("--no-rrd", action="store_true", help="evaluate without writing trial.rrd")
    p.add_argument("--model", choices=MODELS, default=MODELS[0],
                   help="the fit's model, as `gtcapture fit --model` (default %(default)s; capsules-v1: the "
                        "baseline)")
    p.add_argument("--fit-chunk-frames", type=int, default=DEFAULT_CHUNK_FRAMES,
                   help=f"frames per fit task (default {DEFAULT_CHUNK_FRAMES})")
    p.add_argument("--fit-overlap-frames", type=int, default=DEFAULT_OVERLAP_FRAMES,
                   help=f"lead-in frames of every fit chunk after the first (default {DEFAULT_OVERLAP_FRAMES})")
    p.add_argument("--manifest", type=Path, help="where to write this run's manifest "
                   "(default FIRST_SESSION/batch/manifest-<UTC time>.json)")
    p.add_argument("--diff", type=Path, metavar="OLD_MANIFEST",
                   help="report which trials' ground truth moved since that manifest, and by how much")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def digest_cache(session: Session) -> DigestCache:
    return DigestCache(session.path, session.path / "batch" / "digests.json")


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int | None, timeline: Timeline):
    """A distributed.Client on the cluster at `scheduler`, or on a new local cluster of
    `workers` single-threaded worker processes (default os.cpu_count()); its workers warmed up
    (gtcapture.cli.batch_worker).  Marks "queued", "cluster start" and "warm-up" in the
    timeline's lane "cluster" and gives it the workers' CPU seconds once warmed up."""
    from distributed import Client, LocalCluster

    timeline.mark("queued", "cluster")
    if scheduler:
        with Client(scheduler) as client:
            _warm_up(client, timeline)
            yield client
        return
    n = workers or os.cpu_count() or 1
    if n < 1:
        raise InputError(f"--workers must be ≥ 1, got {n}")
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        _warm_up(client, timeline)
        yield client


def _warm_up(client, timeline: Timeline) -> None:
    from gtcapture.cli.batch_worker import WarmUp

    timeline.mark("cluster start", "cluster")
    client.register_plugin(WarmUp())
    timeline.mark("warm-up", "cluster")
    timeline.workers_cpu_s = [round(s, 3) for s in client.run(process_cpu_s).values()]


class BackgroundClient:
    """dask_client(scheduler, workers, timeline), entered and exited on a thread of its own: the
    cluster starts and its workers warm up (seconds of imports) while the caller plans, and it
    stops while the caller writes what comes after the tasks.  `client()` waits for the start (and
    raises its error); `close_soon()` starts the stop; leaving the `with` block waits for it."""

    def __init__(self, scheduler: str | None, workers: int | None, timeline: Timeline) -> None:
        self._context = dask_client(scheduler, workers, timeline)
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch-cluster")
        self._started = self._thread.submit(self._context.__enter__)
        self._stopped: Future | None = None

    def client(self):
        return self._started.result()

    def close_soon(self) -> None:
        # on the thread that entered it (the client's context variables are that thread's); a
        # start that failed has nothing to close
        if self._stopped is None:
            self._stopped = self._thread.submit(lambda: self._started.exception() is None and
                                                self._context.__exit__(None, None, None))

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close_soon()
        try:
            self._stopped.result()
        finally:
            self._thread.shutdown()


# Seconds of each stage's work per Kinect frame of a trial (the fit's per frame it fits, lead-ins
# included), measured by bench/bench_batch.py on its representative dataset (one worker, a quiet
# 2-core machine): the weights of the tasks' critical-path priorities below.  Only their ratios
# matter, and only to the order in which ready tasks start.
STAGE_S_PER_FRAME = {"ingest": 0.0048, "fuse": 0.0040, "fit": 0.0108, "evaluate": 0.0103}
KINECT_HZ = 30.0
# The fit's first and last tasks are short: the body unlocks the chunks, the stitch frees their
# results (every chunk's fit, held by the cluster until then) and unlocks the evaluate; so they
# start before any other ready task.
UNLOCKING_PRIORITY = 2**62
# Trials of equal priority start in their order: the priorities are levels × MAX_TRIALS + a rank.
MAX_TRIALS = 10**6


def _submit_trial(client, plans: list[StagePlan], rank: int, read_threads: int) -> tuple[dict, dict]:
    """Submit a trial's stages that run, chained (one writer of trial.json at a time; the fit's
    chunks run beside the earlier stages), each task with its critical-path priority
    (stage_priorities; ties go to the lower rank, the trial's place in the batch); read_threads:
    each fit chunk's read-ahead threads.  Returns {future: stage} and {chunk future: frames}."""
    running = [p for p in plans if p.runs]
    if not running:
        return {}, {}
    trial = running[0].trial
    # the paired Kinect frames, or the trial's length at the Kinect rate without depth
    n_frames = len(_pairs(trial)) if has_depth(trial) else round(float(trial.meta.get("seconds", 0.0)) * KINECT_HZ)
    fit = next((p for p in running if p.stage.name == "fit"), None)
    chunks = [] if fit is None else plan_chunks(n_frames, fit.parts["settings"]["chunk_frames"],
                                                fit.parts["settings"]["overlap_frames"])
    levels = stage_priorities([p.stage.name for p in running], n_frames, [len(c.frames) for c in chunks])
    priority = {stage: level * MAX_TRIALS + MAX_TRIALS - 1 - rank % MAX_TRIALS for stage, level in levels.items()}
    futures, chunk_frames, prev = {}, {}, []
    for plan in running:
        trial, path, stage = plan.trial, str(plan.trial.path), plan.stage.name
        tag = f"{manifest.trial_name(trial)}-{plan.key[:12]}"
        if stage == "fit":
            settings = plan.parts["settings"]
            body = client.submit(batch_tasks.fit_body, path, settings, key=f"fit-body-{tag}", retries=1,
                                 priority=UNLOCKING_PRIORITY)
            chunk_futs = [client.submit(batch_tasks.fit_chunk, path, c, settings, body, read_threads,
                                        key=f"fit-chunk{c.index}-{tag}", retries=1, priority=priority["fit-chunks"])
                          for c in chunks]
            fut = client.submit(batch_tasks.fit_stitch, path, plan.key, plan.parts, body, chunk_futs, *prev,
                                key=f"fit-{tag}", retries=1, priority=UNLOCKING_PRIORITY)
            futures.update({body: "fit", **{f: "fit" for f in chunk_futs}})
            chunk_frames.update({f: c.stop - c.start for f, c in zip(chunk_futs, chunks)})
        else:
            outputs = [str(p) for p in plan.stage.outputs(trial, plan.options)]
            fut = client.submit(batch_tasks.run_command, path, stage, plan.stage.argv(trial, plan.options),
                                outputs, plan.key, plan.parts, *prev, key=f"{stage}-{tag}", retries=1,
                                priority=priority[stage])
        futures[fut] = stage
        prev = [fut]
    return futures, chunk_frames


def stage_priorities(stages: list[str], n_frames: int, chunk_frames: list[int]) -> dict[str, int]:
    """Dask priorities (higher starts first) of a trial's chained `stages` (in order; "fit"
    stands for its chunks, "fit-chunks", which run beside the stages before it): each task's
    bottom level, the milliseconds of work from its start to the end of the trial along the
    longest chain (critical-path list scheduling, HLFET: Adam, Chandy & Dickson, CACM 17(12), 1974),
    from STAGE_S_PER_FRAME; n_frames: the trial's Kinect frames, chunk_frames: the frames of each
    fit chunk, lead-in included.  So the work that holds up the most of what follows starts
    first, every trial's evaluate — the longest single task, and the last of its chain — after the
    other trials' fits, and the last tasks of a batch end together rather than one by one."""
    out, after = {}, 0.0
    for stage in reversed(stages):
        if stage == "fit":
            chunk_s = max(chunk_frames, default=0) * STAGE_S_PER_FRAME["fit"]
            out["fit-chunks"] = round(1000 * (chunk_s + after))
            continue
        after += n_frames * STAGE_S_PER_FRAME[stage]
        out[stage] = round(1000 * after)
    return out


def read_ahead_threads(client) -> int:
    """Read-ahead threads for each fit chunk: the cores of a worker's machine (its CPU affinity)
    shared among the worker threads on that machine, less the one that fits — 0 (read on the
    fit's thread) when the workers fill their machines, as a local cluster does by default, so no
    worker takes more than its share of the cores from another; the smallest over the workers."""
    workers = client.scheduler_info()["workers"]
    if not workers:
        return 0
    cores = client.run(lambda: len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    threads_on_host: dict[str, int] = {}
    for w in workers.values():
        threads_on_host[w["host"]] = threads_on_host.get(w["host"], 0) + w["nthreads"]
    return max(0, min(cores.get(addr, 1) // threads_on_host[w["host"]] for addr, w in workers.items()) - 1)


def _pairs(trial: Trial):
    from gtcapture.fit.person import pair_frames

    return pair_frames({cam: trial.kinect(cam) for cam in trial.session.camera_names})


def execute(client, plans: dict[Trial, list[StagePlan]], timeline: Timeline, *, progress: bool = True
            ) -> tuple[list[batch_tasks.StageResult], dict[Trial, str]]:
    """Run every plan that runs on the client's cluster; returns the finished stages' results
    and {trial: error} of the trials that failed (their later stages did not run).  Marks
    "submit" and "tasks" in the timeline and gives it every task's interval (Dask's task stream)."""
    from distributed import as_completed, get_task_stream

    owner, chunk_frames, remaining = {}, {}, {}
    read_threads = read_ahead_threads(client)
    with get_task_stream(client) as task_stream:
        for rank, (trial, trial_plans) in enumerate(plans.items()):
            futures, chunks = _submit_trial(client, trial_plans, rank, read_threads)
            owner.update({f: (trial, stage) for f, stage in futures.items()})
            chunk_frames.update(chunks)
            if futures:
                remaining[trial] = len(futures)
        timeline.mark("submit")
        bar_trials = tqdm(total=len(remaining), desc="trials", unit="trial", file=sys.stderr, disable=not progress)
        bar_frames = tqdm(total=sum(chunk_frames.values()), desc="frames fitted", unit="frame", file=sys.stderr,
                          disable=not progress or not chunk_frames)
        results, failures = [], {}
        for fut in as_completed(list(owner), raise_errors=False):
            trial, stage = owner[fut]
            if fut.status == "finished":
                if fut in chunk_frames:
                    bar_frames.update(chunk_frames[fut])
                result = fut.result()
                if isinstance(result, batch_tasks.StageResult):
                    results.append(result)
            elif trial not in failures:
                exc = fut.exception()
                failures[trial] = str(exc) if isinstance(exc, batch_tasks.StageError) else \
                    f"{trial.path} [{stage}]: {type(exc).__name__}: {exc}"
            remaining[trial] -= 1
            if remaining[trial] == 0:
                bar_trials.update()
            fut.release()
        bar_frames.close()
        bar_trials.close()
        timeline.mark("tasks")
    timeline.add_task_stream(task_stream.data)
    return results, failures


def run(args: argparse.Namespace) -> int:
    timeline = Timeline()
    timeline.mark("imports")
    selected = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    unknown = sorted(set(selected) - set(STAGE_NAMES))
    if unknown:
        raise InputError(f"unknown stages {unknown}; known: {list(STAGE_NAMES)}")
    old_manifest = manifest.read_manifest(args.diff) if args.diff else None
    sessions = [Session.open(p) for p in args.sessions]
    caches = {s.path: digest_cache(s) for s in sessions}
    options = {"no_rrd": args.no_rrd, "model": args.model, "chunk_frames": args.fit_chunk_frames, "overlap_frames": args.fit_overlap_frames}
    plan_chunks(1, args.fit_chunk_frames, args.fit_overlap_frames)  # check the chunk settings before any work
    results, failures = [], {}
    # the cluster starts while the batch plans (a run with nothing to run closes it unused)
    with contextlib.nullcontext() if args.dry_run else BackgroundClient(args.scheduler, args.workers, timeline) \
            as cluster:
        plans = {trial: plan_trial(trial, options, caches[s.path], selected, args.force)
                 for s in sessions for trial in (s.trial(tid) for tid in s.trial_ids())}
        for cache in caches.values():
            cache.save()
        timeline.mark("plan")
        n_runs = sum(p.runs for ps in plans.values() for p in ps)
        if args.dry_run:
            for trial, trial_plans in plans.items():
                for p in trial_plans:
                    if p.stage.name in selected:
                        print(f"{manifest.trial_name(trial)} {p.stage.name}: "
                              f"{'runs — ' + p.reason if p.runs else 'current'}")
            print(f"batch --dry-run: {len(plans)} trials, {n_runs} stage runs would run")
            return 0
        if n_runs:
            client = cluster.client()
            timeline.mark("waiting for the cluster")
            print(f"batch: Dask dashboard {client.dashboard_link}", file=sys.stderr)
            results, failures = execute(client, plans, timeline, progress=not args.quiet)
        cluster.close_soon()  # the workers stop while the tables and the manifest are written
        for r in results:
            trial_path = Path(r.trial_path)
            cache = caches[trial_path.parent.parent]
            for rel, (fingerprint, digest) in r.digests.items():
                cache.put(trial_path / rel, fingerprint, digest)
        for cache in caches.values():
            cache.save()

        if "evaluate" in selected:
            _write_tables(sessions)
        timeline.mark("tables")
        seconds = {(r.trial_path, r.stage): r.seconds for r in results}
        entries = {}
        for trial, trial_plans in plans.items():
            entry = manifest.trial_entry(trial, trial_plans, failures.get(trial))
            for stage, e in entry["stages"].items():
                took = seconds.get((str(trial.path), stage))
                e["seconds"], e["cpu_seconds"] = (None, None) if took is None else (took.wall, took.cpu)
            entries[manifest.trial_name(trial)] = entry
        timeline.mark("manifest entries")
    timeline.mark("cluster close")
    run_options = {k: [str(p) for p in v] if k == "sessions" else str(v) if isinstance(v, Path) else v
                   for k, v in vars(args).items() if k not in ("func", "command")}
    manifest_path = manifest.write_manifest(args.manifest or manifest.default_manifest_path(sessions[0]), entries,
                                            options=run_options, timeline=timeline.as_dict())
    print(f"manifest: {manifest_path}", file=sys.stderr)
    if old_manifest is not None:
        _report_diff(old_manifest, manifest.read_manifest(manifest_path), manifest_path)

    n_stages = sum(p.stage.name in selected for ps in plans.values() for p in ps)
    n_not_applicable = len(plans) * len(selected) - n_stages
    print(f"batch: {len(plans)} trials, {n_runs} stage runs, {n_stages - n_runs} up to date, "
          f"{n_not_applicable} not applicable, {len(failures)} failed", file=sys.stderr)
    for error in failures.values():
        print(f"  failed: {error}", file=sys.stderr)
    return 1 if failures else 0


def _write_tables(sessions: list[Session]) -> None:
    for session in sessions:
        reports = [(str(t.meta.get("motion", "")), t.eval_dir / "per_joint.csv")
                   for t in (session.trial(tid) for tid in session.trial_ids())
                   if (t.eval_dir / "per_joint.csv").is_file()]
        if reports:
            motion_table_from_reports(reports, session.path / "eval" / "table_iii.csv")
            write_motion_table_over_trials(reports, session.path / "eval" / "table_iii_trials.csv",
                                           session.path / "eval" / "table_iii.md")


def _report_diff(old: dict, new: dict, new_path: Path) -> None:
    diff = manifest.diff_manifests(old, new)
    out = atomic.write_json(new_path.with_name(new_path.stem + "-diff.json"), diff, overwrite=False)
    for name, d in diff.items():
        if d["status"] == "moved":
            print(f"{name}: ground truth moved: joints {d['mean_joint_position_change_mm']:.1f} mm mean "
                  f"({d['max_joint_position_change_mm']:.1f} max), "
                  f"joint angles {d['mean_joint_angle_change_deg']:.2f}° "
                  f"mean ({d['max_joint_angle_change_deg']:.2f}° max) over {d['frames']} frames")
        else:
            print(f"{name}: {d['status']}")
    print(f"diff: {out}", file=sys.stderr)
