"""The static studio the virtual Kinects see: floor at y = 0, four walls, a few props (world frame).

World frame: origin on the floor at the centre of the capture volume, +y up, the subject faces
+z at the T-pose (BVH convention, docs/conventions.md).  The cameras of `place_cameras` stand
in front of the subject, on the +z side.
"""

from __future__ import annotations

import numpy as np
import trimesh

from gtcapture.errors import InputError
from gtcapture.frames import make_transform

# A small motion-capture room: x from -3.5 to 3.5 m, z from -2 m (the wall behind the
# subject, inside a Kinect v2's 4.5 m range from the nearer camera positions) to 4 m (behind the
# cameras).  Walls are thin boxes.
ROOM_MIN_XZ_M = (-3.5, -2.0)
ROOM_MAX_XZ_M = (3.5, 4.0)
WALL_HEIGHT_M = 3.0
WALL_THICKNESS_M = 0.1
FLOOR_THICKNESS_M = 0.05


def _box(extents_m, centre_world) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents_m, transform=make_transform(np.eye(3), centre_world))


def studio_scene(*, room_min_xz_m: tuple[float, float] = ROOM_MIN_XZ_M,
                 room_max_xz_m: tuple[float, float] = ROOM_MAX_XZ_M, wall_height_m: float = WALL_HEIGHT_M,
                 props: bool = True) -> list[trimesh.Trimesh]:
    """Static studio meshes in the world frame (metres).

    room_min_xz_m, room_max_xz_m : the room's inside corners (x, z), m; it must contain the origin.
    Returns [floor (top face at y = 0), 4 walls, props...]; props are a crate and a stool
    behind and beside the capture volume, so a background model has something to keep.
    """
    (x0, z0), (x1, z1) = (tuple(float(v) for v in room_min_xz_m), tuple(float(v) for v in room_max_xz_m))
    if not (x0 < 0 < x1 and z0 < 0 < z1 and wall_height_m > 0):
        raise InputError(f"the room ({room_min_xz_m}..{room_max_xz_m}, height {wall_height_m}) must contain "
                         "the origin and have a positive height")
    t, h = WALL_THICKNESS_M, wall_height_m
    cx, cz, size_x, size_z = (x0 + x1) / 2, (z0 + z1) / 2, x1 - x0, z1 - z0
    meshes = [_box((size_x + 2 * t, FLOOR_THICKNESS_M, size_z + 2 * t), (cx, -FLOOR_THICKNESS_M / 2, cz)),
              _box((t, h, size_z), (x0 - t / 2, h / 2, cz)), _box((t, h, size_z), (x1 + t / 2, h / 2, cz)),
              _box((size_x, h, t), (cx, h / 2, z0 - t / 2)), _box((size_x, h, t), (cx, h / 2, z1 + t / 2))]
    if props:
        meshes.append(_box((0.6, 0.5, 0.4), (-1.6, 0.25, -1.5)))  # a crate behind-left of the subject
        stool = trimesh.creation.cylinder(radius=0.2, height=0.45,
                                          transform=make_transform(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]),
                                                                   (1.7, 0.225, -0.9)))
        meshes.append(stool)
    return meshes
