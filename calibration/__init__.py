"""Whiteboard extrinsic calibration of the depth cameras, the world frame from the floor, QA and drift checks."""
