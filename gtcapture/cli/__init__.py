"""The `gtcapture` command line.  Each subcommand lives in the module of its concept and
registers itself through a ``register(subparsers)`` function; COMMANDS names the module of each
subcommand, so a command line imports only its own command's module."""

from __future__ import annotations

import argparse
import importlib
import sys

from gtcapture.errors import InputError

# {subcommand: the module whose `register(subparsers)` adds it}; a module may add several.
COMMANDS = {
    "demo": "gtcapture.cli.demo",
    "simulate": "gtcapture.cli.simulate",
    "calibrate": "gtcapture.cli.calibrate",
    "garment": "gtcapture.cli.wearable",
    "receive": "gtcapture.cli.wearable",
    "ingest": "gtcapture.cli.wearable",
    "fuse": "gtcapture.cli.fuse",
    "train": "gtcapture.cli.train",
    "evaluate": "gtcapture.cli.evaluate",
    "bvh": "gtcapture.cli.bvh",
    "import-depth": "gtcapture.cli.import_depth",
    "record": "gtcapture.cli.record",
    "fit": "gtcapture.cli.fit",
    "batch": "gtcapture.cli.batch",
    "view": "gtcapture.cli.view",
}


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of the command line `argv` names: with only its subcommand's module imported
    (and registered) when argv's first word is a known subcommand — the imports of the others
    (open3d, rerun, matplotlib: seconds) are not paid for it —, with every subcommand otherwise
    (no argv, `--help`, a misspelt command: the full list)."""
    parser = argparse.ArgumentParser(
        prog="gtcapture",
        description="Kinect ground truth and garment-IMU motion capture (Xiao & Zarar).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    command = next((a for a in argv or () if not a.startswith("-")), None)
    modules = [COMMANDS[command]] if command in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (InputError, OSError) as e:  # OSError: a missing or existing file, a full or read-only disk
        print(f"gtcapture {args.command}: error: {e}", file=sys.stderr)
        return 2
