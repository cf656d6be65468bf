"""A batch run's timeline: when each of the client's phases ended and when every task ran on which
worker (Dask's task stream), in seconds since the client's process started.

The manifest records it (`"timeline"`), so the wall time a run spent outside its tasks — the
client's imports and planning, the cluster's start and warm-up, workers waiting for work, the
tables and manifest at the end — can be accounted for second by second (bench/bench_batch.py
reads it: `timeline_summary`).  Clocks: the client's and the workers' `time.time()` (the task
stream's); on one machine the same clock, on a cluster as close as the machines' clocks are.
"""

from __future__ import annotations

import time

import psutil


class Timeline:
    """When each phase ended (`mark`), per lane — the client's main thread ("client") and what runs
    beside it, such as the cluster's start ("cluster") —; the client process's CPU seconds at the
    end of each of the client's phases (all its threads: a local cluster's scheduler runs in it);
    the CPU seconds each worker process had used when it was warmed up (`workers_cpu_s`); and the
    tasks (`add_task_stream`)."""

    def __init__(self) -> None:
        process = psutil.Process()
        self.process_start_unix_s = process.create_time()
        self.lanes_s: dict[str, dict[str, float]] = {}
        self.client_cpu_s: dict[str, float] = {}
        self.workers_cpu_s: list[float] = []
        self.tasks: list[dict] = []

    def since_start_s(self, unix_s: float) -> float:
        return round(unix_s - self.process_start_unix_s, 3)

    def mark(self, phase: str, lane: str = "client") -> None:
        """The phase named `phase` of `lane` ends now (it began where the lane's previous one
        ended; the lane's first at the process's start)."""
        self.lanes_s.setdefault(lane, {})[phase] = self.since_start_s(time.time())
        if lane == "client":
            self.client_cpu_s[phase] = round(process_cpu_s(), 3)

    def add_task_stream(self, records: list[dict]) -> None:
        """Dask's task-stream records (distributed.get_task_stream's `data`): each task's compute
        interval, its worker (numbered in order of first appearance) and its final status."""
        workers: dict[str, int] = {}
        for r in sorted(records, key=lambda r: _compute(r)[0]):
            start, stop = _compute(r)
            self.tasks.append({"key": str(r["key"]), "worker": workers.setdefault(r["worker"], len(workers)),
                               "start_s": self.since_start_s(start), "stop_s": self.since_start_s(stop),
                               "status": r.get("status", "OK")})

    def as_dict(self) -> dict:
        return {"process_start_unix_s": self.process_start_unix_s,
                "lanes_s": {lane: dict(phases) for lane, phases in self.lanes_s.items()},
                "client_cpu_s": dict(self.client_cpu_s), "workers_cpu_s": list(self.workers_cpu_s),
                "tasks": list(self.tasks)}


def process_cpu_s() -> float:
    """User + system CPU seconds of this process so far (its start-up and imports included)."""
    cpu = psutil.Process().cpu_times()
    return cpu.user + cpu.system


def _compute(record: dict) -> tuple[float, float]:
    """(start, stop) unix seconds of a task-stream record's compute."""
    s = next(s for s in record["startstops"] if s["action"] == "compute")
    return float(s["start"]), float(s["stop"])


def timeline_summary(timeline: dict, wall_s: float | None = None) -> dict:
    """Where a run's seconds went (`timeline`: a manifest's "timeline"; wall_s: the run's wall
    time as its caller measured it, default the client's last mark): every lane's phases (seconds
    each, in order) and the client's CPU seconds in each of its phases, the CPU seconds of each
    worker's start and warm-up, the time before the first task started and after the last ended, and per
    worker, between the first task's start and the last task's end, its busy and idle seconds, of
    them idle before its first task and after its last (the tail)."""
    lanes = {lane: _durations(phases) for lane, phases in timeline["lanes_s"].items()}
    cpu = {"client_cpu_s": _durations(timeline["client_cpu_s"]), "workers_cpu_at_warm_up_s": timeline["workers_cpu_s"]}
    wall_s = list(timeline["lanes_s"]["client"].values())[-1] if wall_s is None else wall_s
    tasks = timeline["tasks"]
    if not tasks:
        return {"lanes_s": lanes, **cpu, "before_first_task_s": wall_s, "after_last_task_s": 0.0, "workers": []}
    first, last = min(t["start_s"] for t in tasks), max(t["stop_s"] for t in tasks)
    workers = []
    for w in sorted({t["worker"] for t in tasks}):
        mine = [t for t in tasks if t["worker"] == w]
        busy = sum(t["stop_s"] - t["start_s"] for t in mine)
        workers.append({"tasks": len(mine), "busy_s": round(busy, 2), "idle_s": round(last - first - busy, 2),
                        "idle_before_first_s": round(min(t["start_s"] for t in mine) - first, 2),
                        "idle_after_last_s": round(last - max(t["stop_s"] for t in mine), 2)})
    return {"lanes_s": lanes, **cpu, "before_first_task_s": round(first, 2), "tasks_span_s": round(last - first, 2),
            "after_last_task_s": round(wall_s - last, 2), "workers": workers}


def _durations(ends: dict[str, float]) -> dict[str, float]:
    """{phase: its length} from {phase: when it ended}, in order, the first from 0."""
    values = list(ends.values())
    return {name: round(end - before, 3) for (name, end), before in zip(ends.items(), [0.0] + values)}
