"""`gtcapture demo`: a whole synthetic studio session, end to end (grows with the pipeline)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate a studio session and run the pipeline on it")
    p.add_argument("out", nargs="?", default="demo-session", help="output session directory")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    raise NotImplementedError
