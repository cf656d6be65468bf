"""`gtcapture bvh FILE`: summarise a BVH file and optionally export world joint positions."""

from __future__ import annotations

import argparse
from pathlib import Path

from gtcapture import atomic
from gtcapture.bvh import UNITS_M, Bvh, forward_kinematics, guess_unit, vertical_extent
from gtcapture.bvh_parse import read_bvh
from gtcapture.errors import InputError
from gtcapture.retarget import fit_source
from gtcapture.skeleton_maps import SkeletonMap, load_joint_map
from gtcapture.tables import format_csv


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bvh", help="summarise a BVH file; --positions writes world joint positions")
    p.add_argument("file", help="BVH file")
    p.add_argument("--positions", metavar="OUT.csv",
                   help="write world joint positions, one row per frame, columns <joint>_x/_y/_z (file units)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT.csv if it exists")
    p.add_argument("--joint-map", metavar="FILE.json",
                   help="{body joint: source joint} for a skeleton no built-in map fits (docs/bvh.md)")
    p.set_defaults(func=run)


def summary(bvh: Bvh, joint_map: SkeletonMap | None = None) -> str:
    """Human-readable summary: joints, frames, frame rate, channel orders, units guess, height.

    The units guess uses the stature fitted by retargeting when the skeleton is recognised
    (CMU, Bandai Namco, Mixamo, iPi, or by `joint_map`), otherwise the joint extent (which lacks
    the head top)."""
    sk = bvh.skeleton
    lines = [
        f"joints: {sk.n_joints} ({sk.n_channels} channels, {len(sk.end_sites)} end sites)",
        f"frames: {bvh.n_frames}, frame time {bvh.frame_time_s:.6g} s "
        f"({bvh.frame_rate_hz:.4g} fps), duration {bvh.n_frames * bvh.frame_time_s:.3f} s",
    ]
    groups: dict[tuple[str, ...], list[str]] = {}
    for name, ch in zip(sk.names, sk.channels):
        groups.setdefault(ch, []).append(name)
    lines.append("channel orders:")
    for ch, names in groups.items():
        shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
        lines.append(f"  {' '.join(ch) or '(none)'}: {len(names)} joints ({shown})")
    extent = vertical_extent(bvh)
    lines.append(f"body height (joint extent along +y, median over frames): {extent:.4g} file units")
    try:
        fit = fit_source(bvh, joint_map=joint_map)
    except InputError:
        fit = None
        height, how = extent, "joint extent"
    else:
        height, how = fit.height, "stature fitted to bone lengths"
        lines.append(f"skeleton: {fit.kind} (reference pose: {fit.reference}); "
                     f"stature from bone lengths: {fit.height:.4g} file units")
    try:
        unit, m = guess_unit(height)
        lines.append(f"units guess: {unit} ({how} {height:.4g} units = {height * m:.2f} m)")
    except InputError:
        lines.append(f"units guess: unknown ({how} {height:.4g} units fits none of {', '.join(UNITS_M)})")
    lines.append("root: " + ", ".join(sk.names[j] for j in range(sk.n_joints) if sk.parents[j] < 0))
    return "\n".join(lines)


def positions_csv(bvh: Bvh) -> str:
    """World joint positions as CSV text: header <joint>_x,<joint>_y,<joint>_z…, one row per frame."""
    pos, _ = forward_kinematics(bvh)
    return format_csv([f"{n}_{a}" for n in bvh.skeleton.names for a in "xyz"], pos.reshape(bvh.n_frames, -1),
                      float_format="{!r}")


def run(args: argparse.Namespace) -> int:
    joint_map = load_joint_map(args.joint_map) if args.joint_map else None
    if args.positions and not args.overwrite and Path(args.positions).exists():
        raise InputError("exists already; pass --overwrite to replace it", source=args.positions)
    bvh = read_bvh(args.file)
    print(f"{args.file}")
    print(summary(bvh, joint_map))
    if args.positions:
        atomic.write_text(args.positions, positions_csv(bvh), overwrite=args.overwrite)
        print(f"wrote {bvh.n_frames} frames x {bvh.skeleton.n_joints} joints to {args.positions}")
    return 0
