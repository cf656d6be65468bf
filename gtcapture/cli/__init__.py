"""The `gtcapture` command line.  Each subcommand lives in the module of its concept and
registers itself through a ``register(subparsers)`` function listed in COMMAND_MODULES."""

from __future__ import annotations

import argparse
import importlib
import sys

from gtcapture.errors import InputError

# Modules that provide `register(subparsers)`; each adds one or more subcommands.
COMMAND_MODULES = (
    "gtcapture.cli.demo",
    "gtcapture.cli.simulate",
    "gtcapture.cli.calibrate",
    "gtcapture.cli.wearable",
    "gtcapture.cli.fuse",
    "gtcapture.cli.train",
    "gtcapture.cli.evaluate",
    "gtcapture.cli.bvh",
    "gtcapture.cli.import_depth",
    "gtcapture.cli.record",
    "gtcapture.cli.fit",
    "gtcapture.cli.batch",
    "gtcapture.cli.view",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gtcapture",
        description="Kinect ground truth and garment-IMU motion capture (Xiao & Zarar).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (InputError, OSError) as e:  # OSError: a missing or existing file, a full or read-only disk
        print(f"gtcapture {args.command}: error: {e}", file=sys.stderr)
        return 2
