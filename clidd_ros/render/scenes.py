"""The two fixture scenes and their camera trajectories.

* planar flight: a camera looking down at one textured ground plane (z = 0) while it
  translates, yaws, tilts and changes height; every frame is related to frame 0 by an exact
  homography.
* textured room: a camera moving inside a box room (floor, ceiling, four walls) holding two
  free-standing panels, so the scene has depth and essential-matrix VO is well posed.
* rigs in the room: a stereo pair, and two stereo pairs back to back (``rig_extrinsics``),
  carried along the room walk.

World frame: z up. Textures are procedural (seeded), so both scenes are reproducible.
"""
from __future__ import annotations

import numpy as np

from .geometry import Camera, Pose, look_at, rotation_about
from .scene import Scene, TexturedPlane
from .textures import procedural_texture

GROUND_ORIGIN = np.array([-3.0, -2.5, 0.0])
GROUND_SIZE = (6.0, 5.0)  # metres along world x and y
TEXEL_M = 0.005


def planar_scene(seed: int = 7) -> Scene:
    """One 6 m x 5 m textured ground plane centred on the world origin."""
    width, height = GROUND_SIZE
    texture = procedural_texture(int(round(height / TEXEL_M)), int(round(width / TEXEL_M)), seed)
    return Scene((TexturedPlane(GROUND_ORIGIN, (1, 0, 0), (0, 1, 0), width, height, texture),))


def planar_trajectory(frames: int) -> list[Pose]:
    """Camera poses over the ground plane: about 1.2 m of travel, 20 deg of yaw, a few degrees
    of tilt and a 0.4 m descent; neighbouring frames overlap almost entirely."""
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # camera z = world -z
    poses = []
    for k in range(frames):
        s = k / max(frames - 1, 1)
        position = np.array([-0.6 + 1.2 * s, -0.2 + 0.4 * s * s, 2.5 - 0.4 * s])
        yaw = rotation_about((0, 0, 1), np.radians(20.0 * s))
        tilt = rotation_about((1, 0, 0), np.radians(4.0 * np.sin(np.pi * s))) @ \
            rotation_about((0, 1, 0), np.radians(-3.0 * s))
        poses.append(Pose(yaw @ tilt @ down, position))
    return poses


ROOM = (8.0, 6.0, 3.0)  # x, y, z extent; the room spans [-4, 4] x [-3, 3] x [0, 3]
ROOM_TEXEL_M = 0.01


def _plane(origin, u_axis, v_axis, width, height, seed) -> TexturedPlane:
    rows, cols = int(round(height / ROOM_TEXEL_M)), int(round(width / ROOM_TEXEL_M))
    texture = procedural_texture(rows, cols, seed, shapes=rows * cols // 600)
    return TexturedPlane(origin, u_axis, v_axis, width, height, texture)


def room_scene(seed: int = 11) -> Scene:
    """Floor, ceiling, four walls and two panels at different depths, each its own texture."""
    lx, ly, lz = ROOM
    x0, y0 = -lx / 2, -ly / 2
    planes = (
        _plane((x0, y0, 0), (1, 0, 0), (0, 1, 0), lx, ly, seed),  # floor
        _plane((x0, y0, lz), (1, 0, 0), (0, 1, 0), lx, ly, seed + 1),  # ceiling
        _plane((-x0, y0, lz), (0, 1, 0), (0, 0, -1), ly, lz, seed + 2),  # far wall x = +4
        _plane((x0, -y0, lz), (0, -1, 0), (0, 0, -1), ly, lz, seed + 3),  # back wall x = -4
        _plane((x0, -y0, lz), (1, 0, 0), (0, 0, -1), lx, lz, seed + 4),  # left wall y = +3
        _plane((x0, y0, lz), (1, 0, 0), (0, 0, -1), lx, lz, seed + 5),  # right wall y = -3
        _plane((1.0, 0.4, 2.0), (0, -1, 0), (0, 0, -1), 1.4, 1.6, seed + 6),  # near panel
        _plane((2.6, -1.6, 2.4), (0.6, 0.8, 0), (0, 0, -1), 1.6, 2.0, seed + 7),  # angled
    )
    return Scene(planes)


def room_pose(s: float) -> Pose:
    """The room walk at progress ``s`` in [0, 1] (room_trajectory samples it evenly)."""
    position = np.array([-2.5 + 1.3 * s, -0.3 + 0.6 * s, 1.4 + 0.15 * np.sin(np.pi * s)])
    target = np.array([3.5, -0.8 + 1.6 * s, 1.2])
    return look_at(position, target)


def room_trajectory(frames: int) -> list[Pose]:
    """A walk of about 1.3 m forward and 0.6 m sideways with a slow pan, at eye height."""
    return [room_pose(k / max(frames - 1, 1)) for k in range(frames)]


STEREO_BASELINE_M = 0.12
RIG_DEPTH_M = 0.2  # rig4: from the front pair's optical centres back to the rear pair's


def rig_extrinsics(name: str) -> dict[str, Pose]:
    """Camera name -> rig-from-camera pose (the rig frame is cam0's optical frame).

    * ``stereo``: cam0 (left) and cam1 (right), rectified: the same orientation, cam1
      STEREO_BASELINE_M along cam0's x axis (to the right).
    * ``rig4``: that front pair, and a rear pair looking backwards (turned 180 deg about the
      vertical), RIG_DEPTH_M behind it: cam2 left and cam3 right as they look, also
      rectified with the same baseline.
    """
    front = {"cam0": Pose(np.eye(3), np.zeros(3)),
             "cam1": Pose(np.eye(3), np.array([STEREO_BASELINE_M, 0.0, 0.0]))}
    if name == "stereo":
        return front
    if name == "rig4":
        back = rotation_about((0, 1, 0), np.pi)  # optical y points down: a level turn
        return {**front,
                "cam2": Pose(back, np.array([STEREO_BASELINE_M, 0.0, -RIG_DEPTH_M])),
                "cam3": Pose(back, np.array([0.0, 0.0, -RIG_DEPTH_M]))}
    raise ValueError(f"unknown rig {name!r}; choose stereo or rig4")


def stereo_pairs(name: str) -> list[tuple[str, str]]:
    """The rectified (left, right) pairs of rig ``name``."""
    return [("cam0", "cam1")] + ([("cam2", "cam3")] if name == "rig4" else [])


def camera_in_world(rig_pose: Pose, extrinsic: Pose) -> Pose:
    """World-from-camera of a rig camera: world-from-rig composed with rig-from-camera."""
    return Pose(rig_pose.rotation @ extrinsic.rotation,
                rig_pose.position + rig_pose.rotation @ extrinsic.position)


def default_camera(width: int = 320, height: int = 240) -> Camera:
    return Camera.from_fov(width, height, 60.0)
