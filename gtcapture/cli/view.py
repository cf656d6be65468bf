"""`gtcapture view TRIAL|SESSION [--web] [--port P]`: open recordings in rerun's viewer.

A trial opens its trial.rrd; a session opens every trial's recording in one viewer (one
recording per trial, each with its stored layout) and SESSION/session.rrd with Table III.
Natively the viewer is spawned and, once the files are loaded, its time cursor is put at the
start of the motion (recorded by `evaluate` in trial.json) and paused.  With --web the files are
served to rerun's web viewer on localhost and its URL is printed; this runs until interrupted.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from eval.rerun_log import TIMELINE
from eval.trial_recording import SESSION_RRD, motion_start_timeline_s
from gtcapture import layout
from gtcapture.errors import InputError

DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="open a trial's or a whole session's recordings in rerun's viewer")
    p.add_argument("path", type=Path, help="a trial directory (trial.rrd) or a session directory (every trial)")
    p.add_argument("--web", action="store_true", help="serve rerun's web viewer on localhost and print its URL")
    p.add_argument("--port", type=int, default=None,
                   help=f"web: the page's port (default {DEFAULT_WEB_PORT}; data on the next port); "
                        f"native: the viewer's port (default {DEFAULT_GRPC_PORT})")
    p.set_defaults(func=run)


def recordings(path: Path) -> tuple[list[Path], float | None]:
    """The .rrd files to open for a trial or session directory, and the time (s on the trial
    timeline) to start at: the first trial's motion start.  InputError if there is none."""
    path = Path(path)
    if (path / "trial.json").is_file():
        trial = layout.Trial.open(path)
        if not trial.rrd_path.is_file():
            raise InputError("no recording (run `gtcapture evaluate` on the trial)", source=str(trial.rrd_path))
        return [trial.rrd_path], motion_start_timeline_s(trial)
    if not (path / "session.json").is_file():
        raise InputError("neither a trial (trial.json) nor a session (session.json)", source=str(path))
    session = layout.Session.open(path)
    trials = [session.trial(tid) for tid in session.trial_ids()]
    trials = [t for t in trials if t.rrd_path.is_file()]
    if not trials:
        raise InputError("no trial has a recording (run `gtcapture evaluate` on the session)", source=str(path))
    files = [t.rrd_path for t in trials]
    if (session.path / SESSION_RRD).is_file():
        files.append(session.path / SESSION_RRD)
    return files, motion_start_timeline_s(trials[0])


def rerun_executable() -> str:
    """The `rerun` viewer of the installed rerun-sdk (beside this Python), else the one on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    found = str(beside) if beside.is_file() else shutil.which("rerun")
    if found is None:
        raise InputError("rerun's viewer executable was not found (pip install rerun-sdk)")
    return found


def web_url(web_port: int, grpc_port: int) -> str:
    """The web viewer page that connects to the data server on localhost."""
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"


def serve_web(files: list[Path], *, web_port: int = DEFAULT_WEB_PORT, grpc_port: int | None = None
              ) -> tuple[subprocess.Popen, str]:
    """Start rerun serving `files` to its web viewer on 127.0.0.1; returns the process and the URL."""
    grpc_port = web_port + 1 if grpc_port is None else grpc_port
    proc = subprocess.Popen([rerun_executable(), *map(str, files), "--serve-web", "--bind", "127.0.0.1",
                             "--web-viewer-port", str(web_port), "--port", str(grpc_port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return proc, web_url(web_port, grpc_port)


def open_native(files: list[Path], start_s: float | None, *, port: int = DEFAULT_GRPC_PORT) -> None:
    """Spawn the native viewer, open the files and put the time cursor at start_s, paused."""
    import rerun as rr

    viewer = rr.Viewer.spawn(port=port, detach_process=True, hide_welcome_screen=True,
                             executable_path=rerun_executable())
    viewer.open([str(f.resolve()) for f in files])
    if start_s is not None:
        viewer.set_time(TIMELINE, duration=start_s, play_state="paused")


def run(args: argparse.Namespace) -> int:
    files, start_s = recordings(args.path)
    if not args.web:
        open_native(files, start_s, port=args.port or DEFAULT_GRPC_PORT)
        print(f"opened {len(files)} recording(s) in rerun's viewer" +
              ("" if start_s is None else f", time cursor at the motion start ({start_s:.2f} s)"))
        return 0
    proc, url = serve_web(files, web_port=args.port or DEFAULT_WEB_PORT)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # a plain kill also stops the server below
    print(f"serving {len(files)} recording(s); open {url}  (Ctrl-C stops)", flush=True)
    try:
        while proc.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return 0 if proc.returncode in (0, -15, None) else int(proc.returncode)
