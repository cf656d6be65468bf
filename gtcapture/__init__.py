"""gtcapture: ground truth from two Kinects and estimates from a sensor garment (Xiao & Zarar).

The `gtcapture` package holds the ground-truth side and the shell: frames and transforms,
the on-disk layout, depth frames and camera models, BVH I/O, the body model, the studio
simulator and the CLI.  See docs/conventions.md for frames, units and quaternion order.
"""

__version__ = "0.1.0"
