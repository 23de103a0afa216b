"""Pinhole camera, camera poses and the plane-induced homographies of the renderer.

Conventions (those of ROS optical frames and OpenCV): the camera looks along +z, x points
right, y down. A pose is world-from-camera: ``rotation`` maps camera axes into the world and
``position`` is the camera centre in the world. Pixel coordinates put integer values at pixel
centres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics of an undistorted ``width`` x ``height`` image."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @classmethod
    def from_fov(cls, width: int, height: int, horizontal_fov_deg: float) -> Camera:
        """Square pixels, principal point at the image centre."""
        focal = float(0.5 * width / np.tan(np.radians(horizontal_fov_deg) / 2))
        return cls(width, height, focal, focal, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:  # the usual name of the intrinsics matrix
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Pose:
    """World-from-camera rigid transform."""

    rotation: np.ndarray  # (3, 3), columns = camera x, y, z axes in world coordinates
    position: np.ndarray  # (3,), camera centre in world coordinates

    def __post_init__(self):
        rotation = np.asarray(self.rotation, dtype=np.float64)
        position = np.asarray(self.position, dtype=np.float64).reshape(3)
        if rotation.shape != (3, 3):
            raise ValueError(f"rotation must be 3x3, got shape {rotation.shape}")
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or \
                np.linalg.det(rotation) < 0:
            raise ValueError("rotation must be a proper rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "position", position)

    def project(self, camera: Camera, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> pixels (N, 2); points must lie in front of the camera."""
        cam = (np.asarray(points, dtype=np.float64) - self.position) @ self.rotation
        pix = cam @ camera.K.T
        return pix[:, :2] / pix[:, 2:3]


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> Pose:
    """Pose of a camera at ``position`` looking at ``target``, image 'up' towards ``up``."""
    position = np.asarray(position, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - position
    if np.linalg.norm(forward) == 0:
        raise ValueError("look_at: position and target coincide")
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose(np.stack([x, y, z], axis=1), position)


def rotation_about(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation matrix about a (not necessarily unit) axis."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * skew + (1 - np.cos(angle_rad)) * skew @ skew


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (geometry_msgs order)."""
    m = np.asarray(rotation, dtype=np.float64)
    # The largest of the four candidate squares gives a well-conditioned division.
    squares = np.array([1 + m[0, 0] - m[1, 1] - m[2, 2], 1 - m[0, 0] + m[1, 1] - m[2, 2],
                        1 - m[0, 0] - m[1, 1] + m[2, 2], 1 + m[0, 0] + m[1, 1] + m[2, 2]])
    k = int(np.argmax(squares))
    q = np.empty(4)
    q[k] = 0.5 * np.sqrt(squares[k])
    s = 0.25 / q[k]
    if k == 0:
        q[1], q[2], q[3] = (m[0, 1] + m[1, 0]) * s, (m[0, 2] + m[2, 0]) * s, (m[2, 1] - m[1, 2]) * s
    elif k == 1:
        q[0], q[2], q[3] = (m[0, 1] + m[1, 0]) * s, (m[1, 2] + m[2, 1]) * s, (m[0, 2] - m[2, 0]) * s
    elif k == 2:
        q[0], q[1], q[3] = (m[0, 2] + m[2, 0]) * s, (m[1, 2] + m[2, 1]) * s, (m[1, 0] - m[0, 1]) * s
    else:
        q[0], q[1], q[2] = (m[2, 1] - m[1, 2]) * s, (m[0, 2] - m[2, 0]) * s, (m[1, 0] - m[0, 1]) * s
    return q if q[3] >= 0 else -q


def quaternion_to_rotation(q) -> np.ndarray:
    """Quaternion (x, y, z, w), normalised here -> rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def plane_to_image_homography(camera: Camera, pose: Pose, origin, u_axis, v_axis) -> np.ndarray:
    """3x3 H with pixel ~ H @ (a, b, 1) for the plane point origin + a*u_axis + b*v_axis."""
    basis = np.stack([np.asarray(u_axis, float), np.asarray(v_axis, float),
                      np.asarray(origin, float) - pose.position], axis=1)
    return camera.K @ pose.rotation.T @ basis


def homography_between(camera: Camera, pose_from: Pose, pose_to: Pose, origin, u_axis,
                       v_axis) -> np.ndarray:
    """3x3 H mapping pixels of the plane seen from ``pose_from`` to pixels seen from ``pose_to``.

    Normalised so that H[2, 2] == 1.
    """
    h_from = plane_to_image_homography(camera, pose_from, origin, u_axis, v_axis)
    h_to = plane_to_image_homography(camera, pose_to, origin, u_axis, v_axis)
    h = h_to @ np.linalg.inv(h_from)
    return h / h[2, 2]


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) pixels under the 3x3 homography ``h``."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    mapped = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ np.asarray(h).T
    return mapped[:, :2] / mapped[:, 2:3]
