"""The batch's tasks, as Dask runs them on its workers (module-level functions of picklable
arguments, so any worker process — local or on another machine — can import and run them).

Every task that writes a trial's outputs hashes them and records the stage key in trial.json
(gtcapture.cli.stage_keys.record_key) after the stage's own `Trial.record_outputs`: an output
without a recorded key is never taken as current, so a task killed mid-way is simply redone.
A task raises StageError naming the trial, the stage and the error; Dask retries it once.
Every task times itself twice: wall seconds, and the CPU seconds of its worker process (its own
threads included; a worker runs one task at a time), which a machine shared with other work
does not inflate.
"""

from __future__ import annotations

import contextlib
import io
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gtcapture.cli import chunked_fit
from gtcapture.cli.fit import fit_settings, parse_smooth_cutoff, write_ground_truth
from gtcapture.cli.stage_keys import record_key
from gtcapture.content_hash import file_digest, stat_fingerprint
from gtcapture.layout import Trial

LOG_TAIL_CHARS = 2000


class StageError(Exception):
    """A stage of a trial failed: the message names the trial, the stage and the error."""


@dataclass(frozen=True)
class Seconds:
    """Wall and CPU seconds of a task (or summed over a stage's tasks)."""

    wall: float
    cpu: float

    def __add__(self, other: Seconds) -> Seconds:
        return Seconds(self.wall + other.wall, self.cpu + other.cpu)


class _Stopwatch:
    """Seconds since it was made: `elapsed()`."""

    def __init__(self) -> None:
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def elapsed(self) -> Seconds:
        return Seconds(time.perf_counter() - self._wall, time.process_time() - self._cpu)


@dataclass(frozen=True)
class StageResult:
    """What a finished stage reports: trial path, stage, the seconds its tasks took, and
    {output path inside the trial: (stat fingerprint, digest)} for the client's digest cache."""

    trial_path: str
    stage: str
    seconds: Seconds
    digests: dict


@contextlib.contextmanager
def _stage_context(trial: Trial, stage: str):
    """Capture the stage's printing; turn any error into a StageError with the log's tail."""
    log = io.StringIO()
    try:
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            yield
    except Exception as e:  # noqa: BLE001 — every failure of a stage is reported, not fatal
        tail = log.getvalue()[-LOG_TAIL_CHARS:].strip()
        detail = f"{type(e).__name__}: {e}" + (f"\n{tail}" if tail else "")
        if not isinstance(e, (OSError, ValueError)):
            detail += "\n" + "".join(traceback.format_exception(e)[-3:])
        raise StageError(f"{trial.path} [{stage}]: {detail}") from None


def _record(trial: Trial, outputs: list[str], key: str, parts: dict) -> dict:
    digests, rel = {}, {}
    for p in outputs:
        name = Path(p).relative_to(trial.path).as_posix()
        digests[name] = (stat_fingerprint(p), file_digest(p))
        rel[name] = digests[name][1]
    record_key(trial, [Path(p) for p in outputs], key, parts, rel)
    return digests


def run_command(trial_path: str, stage: str, argv: list[str], outputs: list[str], key: str, parts: dict,
                *after) -> StageResult:
    """Run a stage's gtcapture command on a trial; `after`: results of the tasks it waits for."""
    from gtcapture.cli import build_parser

    trial = Trial.open(trial_path)
    clock = _Stopwatch()
    with _stage_context(trial, stage):
        args = build_parser(argv).parse_args(argv)
        code = int(args.func(args) or 0)
        if code:
            raise RuntimeError(f"`gtcapture {' '.join(argv)}` exited with {code}")
        digests = _record(trial, outputs, key, parts)
    return StageResult(trial_path, stage, clock.elapsed(), digests)


def fit_body(trial_path: str, settings: dict) -> tuple[chunked_fit.ChunkBody, Seconds]:
    """The body the trial's chunks fit with (chunked_fit.fit_body) and the seconds it took."""
    trial = Trial.open(trial_path)
    clock = _Stopwatch()
    with _stage_context(trial, "fit"):
        return chunked_fit.fit_body(trial, settings), clock.elapsed()


def fit_chunk(trial_path: str, chunk: chunked_fit.Chunk, settings: dict, body: tuple[chunked_fit.ChunkBody, Seconds],
              read_threads: int):
    """One chunk's fit (read_threads: as chunked_fit.fit_chunk): (chunk, fit, t_s, damaged, seconds)."""
    trial = Trial.open(trial_path)
    clock = _Stopwatch()
    with _stage_context(trial, "fit"):
        fit, t_s, damaged = chunked_fit.fit_chunk(trial, chunk, settings, body[0], read_threads=read_threads)
    return chunk, fit, t_s, damaged, clock.elapsed()


def fit_stitch(trial_path: str, key: str, parts: dict, body: tuple[chunked_fit.ChunkBody, Seconds], chunks: list,
               *after) -> StageResult:
    """Stitch the chunks' fits, write gt/skeleton.bvh and gt/confidence.csv as `gtcapture fit`
    does, record them with the fit's settings, the chunking and the seams."""
    trial = Trial.open(trial_path)
    clock = _Stopwatch()
    with _stage_context(trial, "fit"):
        settings = parts["settings"]
        fit, t_s, seam_mm = chunked_fit.stitch([c[0] for c in chunks], [c[1] for c in chunks],
                                               [c[2] for c in chunks], parse_smooth_cutoff(settings["smooth_cutoff"]))
        damaged = np.concatenate([c[3][c[0].lead_in:] for c in chunks])
        write_ground_truth(trial, fit, t_s, damaged, overwrite=True)
        outputs = [trial.skeleton_path, trial.confidence_path]
        trial.record_outputs("fit", outputs, damaged_frames=int(damaged.sum()),
                             **fit_settings(fit, settings["model"], chunked_fit.latency_overrides(trial, settings),
                                            body[0].source, settings["smooth_cutoff"]),
                             chunk_frames=settings["chunk_frames"], overlap_frames=settings["overlap_frames"],
                             seam_mm=[None if not np.isfinite(s) else round(float(s), 2) for s in seam_mm])
        digests = _record(trial, [str(p) for p in outputs], key, parts)
    seconds = sum((c[4] for c in chunks), body[1]) + clock.elapsed()
    return StageResult(trial_path, "fit", seconds, digests)
