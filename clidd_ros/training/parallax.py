"""Training pairs with real parallax and occlusion: 3D scenes of textured rectangles rendered by
:mod:`clidd_ros.render`, the training photographs as textures, from two camera poses.

A homography warps a photo as if the world were one plane; these pairs have depth. Each scene
is a back wall at 4-7 m, an optional floor and 2-4 free-standing panels between the camera and
the wall (tilted up to 50 degrees), each textured with a random training photograph at about
one texel per pixel (``TEXELS_PER_PIXEL``, so the texture is neither blurred nor aliased).
Camera A looks at the wall; camera B is moved 3-15 % of the wall distance (sideways, forwards,
up) and looks at a point near A's, rolled up to ``MAX_ROLL_DEG``: the panels slide over the
wall, hide parts of it and show others.

Correspondences are exact: a teacher keypoint of A is lifted with A's depth, moved into B and
projected. It is visible in B when it lands inside B (2 px margin), in front of B, and B's own
depth there agrees (``DEPTH_TOLERANCE``): otherwise it is occluded in B and left out of the
descriptor loss. A keypoint whose 3x3 depth neighbourhood in A spans a depth edge is not
visible either (its depth is a mix of two surfaces).

ROS-free, numpy + OpenCV; deterministic for a seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..render import Camera, Pose, Scene, TexturedPlane, look_at, render, rotation_about, to_uint8

TEXELS_PER_PIXEL = 1.3
DEPTH_TOLERANCE = 0.01  # relative: B's depth must be within 1 % of the moved point's
EDGE_TOLERANCE = 0.03  # relative depth spread in a keypoint's 3x3 neighbourhood in A
MAX_ROLL_DEG = 15.0
MARGIN = 2.0
SUPERSAMPLE = 2
UP = np.array([0.0, 0.0, 1.0])  # world z is up (the renderer's look_at convention)


@dataclass(frozen=True)
class ParallaxPair:
    image_a: np.ndarray  # (S, S, 3) uint8
    image_b: np.ndarray
    depth_a: np.ndarray  # (S, S) float64 camera-frame z, inf where nothing was hit
    depth_b: np.ndarray
    camera: Camera
    pose_a: Pose  # world-from-camera
    pose_b: Pose


def _texture(photo: np.ndarray, width_m: float, height_m: float, metres_per_texel: float,
             rng: np.random.Generator) -> np.ndarray:
    """A random crop of ``photo`` with the plane's aspect, resized to ``metres_per_texel``."""
    cols = max(8, int(round(width_m / metres_per_texel)))
    rows = max(8, int(round(height_m / metres_per_texel)))
    height, width = photo.shape[:2]
    aspect = cols / rows
    crop_w = min(width, int(height * aspect))
    crop_h = min(height, int(crop_w / aspect))
    crop_w = max(8, int(crop_h * aspect))
    x = int(rng.integers(0, width - crop_w + 1))
    y = int(rng.integers(0, height - crop_h + 1))
    crop = photo[y:y + crop_h, x:x + crop_w]
    interpolation = cv2.INTER_AREA if crop_w > cols else cv2.INTER_LINEAR
    return cv2.resize(crop, (cols, rows), interpolation=interpolation)


def _panel_axes(facing: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Unit u (horizontal-ish) and v (downwards-ish) axes of a panel whose normal is
    ``facing`` turned by up to 50 degrees of yaw and 30 of pitch."""
    normal = rotation_about(UP, np.radians(rng.uniform(-50, 50))) @ facing
    side = np.cross(UP, normal)
    normal = rotation_about(side, np.radians(rng.uniform(-30, 30))) @ normal
    u_axis = np.cross(UP, normal)
    u_axis /= np.linalg.norm(u_axis)
    v_axis = np.cross(normal, u_axis)
    v_axis /= np.linalg.norm(v_axis)
    return u_axis, -v_axis if v_axis[2] > 0 else v_axis


def random_pair(photos: list[np.ndarray], size: int, rng: np.random.Generator) -> ParallaxPair:
    """One rendered pair (see the module doc) of ``size`` x ``size`` px."""
    fov = rng.uniform(50.0, 80.0)
    camera = Camera.from_fov(size, size, fov)
    wall_distance = rng.uniform(4.0, 7.0)
    eye = np.array([0.0, 0.0, 1.5])
    target = np.array([wall_distance, rng.uniform(-1.0, 1.0), 1.5 + rng.uniform(-0.5, 0.5)])
    pose_a = look_at(eye, target)

    def pick() -> np.ndarray:
        return photos[int(rng.integers(len(photos)))]

    planes = []
    # the back wall, wide enough for both views
    half = wall_distance * np.tan(np.radians(fov / 2)) * 2.2
    metres = wall_distance / camera.fx / TEXELS_PER_PIXEL
    planes.append(TexturedPlane((wall_distance, half, 1.5 + half), (0, -1, 0), (0, 0, -1),
                                2 * half, 2 * half, _texture(pick(), 2 * half, 2 * half,
                                                             metres, rng)))
    if rng.random() < 0.5:  # a floor from under the camera to the wall
        metres = 3.0 / camera.fx / TEXELS_PER_PIXEL
        planes.append(TexturedPlane((0.5, half, 0.0), (1, 0, 0), (0, -1, 0),
                                    wall_distance - 0.5, 2 * half,
                                    _texture(pick(), wall_distance - 0.5, 2 * half, metres,
                                             rng)))
    facing = -(target - eye) / np.linalg.norm(target - eye)
    for _ in range(int(rng.integers(2, 5))):
        distance = rng.uniform(1.5, wall_distance - 1.0)
        width_m, height_m = rng.uniform(0.5, 2.0, 2) * distance / 3.0
        # centre on a random ray inside A's field of view
        ray = pose_a.rotation @ np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
        centre = eye + distance * ray / np.linalg.norm(ray)
        u_axis, v_axis = _panel_axes(facing, rng)
        origin = centre - 0.5 * width_m * u_axis - 0.5 * height_m * v_axis
        metres = distance / camera.fx / TEXELS_PER_PIXEL
        planes.append(TexturedPlane(origin, u_axis, v_axis, width_m, height_m,
                                    _texture(pick(), width_m, height_m, metres, rng)))
    scene = Scene(tuple(planes))
    baseline = wall_distance * rng.uniform(0.03, 0.15)
    direction = np.array([rng.uniform(-0.5, 0.5), rng.choice([-1, 1]) * rng.uniform(0.5, 1),
                          rng.uniform(-0.3, 0.3)])
    eye_b = eye + baseline * direction / np.linalg.norm(direction)
    target_b = target + np.array([0.0, *rng.uniform(-0.6, 0.6, 2)])
    looking = look_at(eye_b, target_b)
    # roll about B's own optical axis (camera z)
    roll = rotation_about(np.array([0.0, 0.0, 1.0]),
                          np.radians(rng.uniform(-MAX_ROLL_DEG, MAX_ROLL_DEG)))
    pose_b = Pose(looking.rotation @ roll, eye_b)
    image_a, depth_a = render(scene, camera, pose_a, SUPERSAMPLE)
    image_b, depth_b = render(scene, camera, pose_b, SUPERSAMPLE)
    return ParallaxPair(to_uint8(image_a), to_uint8(image_b), depth_a, depth_b, camera,
                        pose_a, pose_b)


def _depth_at(depth: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth at the nearest pixel of each (N, 2) point, and whether its 3x3 neighbourhood
    lies on one surface (finite, relative spread <= EDGE_TOLERANCE)."""
    height, width = depth.shape
    cols = np.clip(np.rint(points[:, 0]).astype(int), 0, width - 1)
    rows = np.clip(np.rint(points[:, 1]).astype(int), 0, height - 1)
    padded = np.pad(depth, 1, mode="edge")
    window = np.stack([padded[rows + dy, cols + dx] for dy in range(3) for dx in range(3)])
    with np.errstate(invalid="ignore"):
        spread = (window.max(axis=0) - window.min(axis=0)) / window.min(axis=0)
    flat = np.isfinite(window).all(axis=0) & (spread <= EDGE_TOLERANCE)
    return depth[rows, cols], flat


def correspondences(pair: ParallaxPair, keypoints_a: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """A's (N, 2) pixel keypoints in B, and which of them B sees (see the module doc)."""
    points = np.asarray(keypoints_a, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    depth, flat = _depth_at(pair.depth_a, points)
    k_inv = np.linalg.inv(pair.camera.K)
    rays = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ k_inv.T
    safe = np.where(np.isfinite(depth), depth, 1.0)
    world = (rays * safe[:, None]) @ pair.pose_a.rotation.T + pair.pose_a.position
    in_b = (world - pair.pose_b.position) @ pair.pose_b.rotation
    z_b = in_b[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (in_b @ pair.camera.K.T)[:, :2] / z_b[:, None]
    size = np.array([pair.camera.width, pair.camera.height]) - 1 - MARGIN
    inside = (z_b > 1e-6) & np.all((pixels >= MARGIN) & (pixels <= size), axis=1)
    pixels = np.where(inside[:, None], pixels, -1.0)
    seen, flat_b = _depth_at(pair.depth_b, pixels)
    with np.errstate(invalid="ignore"):
        agrees = np.abs(seen - z_b) <= DEPTH_TOLERANCE * np.abs(z_b)
    visible = flat & np.isfinite(depth) & inside & flat_b & agrees
    return pixels.astype(np.float32), visible


__all__ = ["ParallaxPair", "correspondences", "random_pair"]
