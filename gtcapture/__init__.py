"""gtcapture: ground truth from two Kinects and estimates from a sensor garment (Xiao & Zarar).

This package is the core every other package builds on (frames and transforms, the on-disk
layout and its files, depth frames and camera models, BVH I/O, the body model, retargeting) and
holds three rooms above it: `gtcapture.sim` (the studio simulator), `gtcapture.fit` (the
ground-truth skeleton fit) and `gtcapture.cli` (the shell).  See docs/architecture.md for the
layers and docs/conventions.md for frames, units and quaternion order.
"""

__version__ = "0.1.0"
