"""`gtcapture simulate OUT`: write a whole synthetic studio session (gtcapture.sim.session)."""

from __future__ import annotations

import argparse

from gtcapture.sim.programs import MOTION_TYPES
from gtcapture.sim.sensor_effects import EFFECT_NAMES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="write a synthetic studio session (board, background, trials, truth)",
                       description="Simulate a studio session: two virtual Kinects, the whiteboard recording, "
                                   "empty-room frames and N trials of one motion, with the garment's packets "
                                   "and the truth behind everything in OUT/truth/.")
    p.add_argument("out", help="new session directory")
    p.add_argument("--motion", default="upper-arms", metavar="{" + ",".join(MOTION_TYPES) + ",FILE.bvh}",
                   help="procedural motion type or a BVH file to retarget (default: upper-arms)")
    p.add_argument("--joint-map", metavar="FILE.json",
                   help="{body joint: source joint} for a BVH skeleton no built-in map fits (docs/bvh.md)")
    p.add_argument("--seconds", type=float, default=None, help="trial length, s (default: the motion's own)")
    p.add_argument("--speed", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("--trials", type=int, default=1, help="number of trials (default 1)")
    p.add_argument("--repetitions", type=int, default=None, help="repetitions per trial (default: fit --seconds)")
    p.add_argument("--kinect", choices=("v1", "v2"), default="v2")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-depth", action="store_true",
                   help="skip rendering depth (no board, background or trial depth): fast IMU-only sessions")
    p.add_argument("--workers", type=int, default=2, help="processes rendering depth, one camera each (default 2)")
    p.add_argument("--without-effect", action="append", default=[], metavar="EFFECT",
                   help="switch a Kinect effect off (repeatable; 'all' = the noise model alone): "
                        + ", ".join(EFFECT_NAMES))
    p.add_argument("--with-effect", action="append", default=[], metavar="EFFECT",
                   help="switch on an effect the sensor leaves off by default (repeatable), e.g. multipath")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gtcapture.sim.session import SimulationConfig, simulate_session

    config = SimulationConfig(motion=args.motion, seconds=args.seconds, speed=args.speed, trials=args.trials,
                              kinect=args.kinect, seed=args.seed, depth=not args.no_depth,
                              repetitions=args.repetitions, workers=args.workers, joint_map=args.joint_map,
                              effects_off=EFFECT_NAMES if "all" in args.without_effect else tuple(args.without_effect),
                              effects_on=tuple(args.with_effect))
    session = simulate_session(args.out, config, progress=not args.quiet)
    print(f"wrote {session.path} ({len(session.trial_ids())} trials: {', '.join(session.trial_ids())})")
    return 0
