"""The committed fixture bags (bags/planar_flight, bags/textured_room), rendered exactly.

``clidd-bag generate`` calls :func:`generate`; bags/README.md documents topics, ground truth
and provenance. Rendering is deterministic (seeded procedural textures, fixed trajectories,
fixed start time), so regenerating gives the same pixels.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from msg_adapters import numpy_to_image

from ..bagio import BagWriter
from ..bagio import messages as m
from ..render import Camera, Pose, render, rotation_to_quaternion, to_uint8
from ..render.scenes import (
    default_camera,
    planar_scene,
    planar_trajectory,
    room_scene,
    room_trajectory,
)

START_NS = 1_700_000_000 * 1_000_000_000
FRAME_ID = "camera_optical"
WORLD_FRAME = "world"
MONO_TOPIC = "/camera/image_mono"
COLOR_TOPIC = "/camera/image_color"
COMPRESSED_TOPIC = "/camera/image_color/compressed"
INFO_TOPIC = "/camera/camera_info"
POSE_TOPIC = "/camera/pose"
HOMOGRAPHY_TOPIC = "/ground_truth/homography_to_first"
SUPERSAMPLE = 3
JPEG_QUALITY = 90
IMAGE_TYPE, COMPRESSED_TYPE = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"

# name -> (description, frames, rate Hz); sized so that each bag stays under 5 MB.
FIXTURES = {
    "planar_flight": ("camera flying over a textured plane; homographies to frame 0", 20, 10.0),
    "textured_room": ("camera moving inside a room of textured planes; poses", 30, 10.0),
}


def _intrinsics(camera: Camera, rate_hz: float) -> m.Intrinsics:
    return m.Intrinsics(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy,
                        rate_hz=rate_hz)


def _write_sequence(out: Path, scene, poses: list[Pose], camera: Camera, rate_hz: float,
                    planar: bool, overwrite: bool, description: str) -> Path:
    """planar: also rgb8 images and the homography topic (the ground is scene.planes[0])."""
    intrinsics = _intrinsics(camera, rate_hz)
    image_cls = m.TYPES[IMAGE_TYPE]
    custom = {"generator": "clidd-bag generate (clidd_ros.tools.fixtures)",
              "description": description, "supersample": str(SUPERSAMPLE)}
    with BagWriter(out, overwrite=overwrite, custom_data=custom) as bag:
        topics = {
            MONO_TOPIC: bag.add_topic(MONO_TOPIC, IMAGE_TYPE),
            COMPRESSED_TOPIC: bag.add_topic(COMPRESSED_TOPIC, COMPRESSED_TYPE),
            INFO_TOPIC: bag.add_topic(INFO_TOPIC, "sensor_msgs/msg/CameraInfo"),
            POSE_TOPIC: bag.add_topic(POSE_TOPIC, "geometry_msgs/msg/PoseStamped"),
        }
        if planar:
            topics[COLOR_TOPIC] = bag.add_topic(COLOR_TOPIC, IMAGE_TYPE)
            topics[HOMOGRAPHY_TOPIC] = bag.add_topic(HOMOGRAPHY_TOPIC,
                                                     "std_msgs/msg/Float64MultiArray")
            ground = scene.planes[0]
            to_first = ground.homography(camera, poses[0])
        for k, pose in enumerate(poses):
            t_ns = START_NS + round(k * 1e9 / rate_hz)
            head = m.header(t_ns, FRAME_ID)
            rgb = to_uint8(render(scene, camera, pose, SUPERSAMPLE)[0])
            mono = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            bag.write_message(topics[MONO_TOPIC], t_ns,
                              numpy_to_image(mono, "mono8", head, msg_cls=image_cls))
            bag.write_message(topics[COMPRESSED_TOPIC], t_ns,
                              m.compressed_image(rgb, head, "jpeg", JPEG_QUALITY))
            bag.write_message(topics[INFO_TOPIC], t_ns, m.camera_info(intrinsics, head))
            bag.write_message(topics[POSE_TOPIC], t_ns, m.pose_stamped(
                rotation_to_quaternion(pose.rotation), pose.position,
                m.header(t_ns, WORLD_FRAME)))
            if planar:
                bag.write_message(topics[COLOR_TOPIC], t_ns,
                                  numpy_to_image(rgb, "rgb8", head, msg_cls=image_cls))
                h = to_first @ np.linalg.inv(ground.homography(camera, pose))
                bag.write_message(topics[HOMOGRAPHY_TOPIC], t_ns, m.matrix_message(h / h[2, 2]))
    return out


def generate(name: str, out: str | Path, frames: int | None = None,
             rate_hz: float | None = None, width: int = 320, height: int = 240,
             overwrite: bool = False) -> Path:
    """Render fixture ``name`` (see FIXTURES; frames and rate default to its own) into the
    rosbag2 folder ``out``."""
    if name not in FIXTURES:
        raise ValueError(f"unknown fixture {name!r}; choose one of {', '.join(FIXTURES)}")
    description, default_frames, default_rate = FIXTURES[name]
    frames = default_frames if frames is None else frames
    rate_hz = default_rate if rate_hz is None else rate_hz
    if frames < 2:
        raise ValueError(f"a fixture needs at least 2 frames, got {frames}")
    if rate_hz <= 0:
        raise ValueError(f"rate must be positive, got {rate_hz}")
    camera = default_camera(width, height)
    if name == "planar_flight":
        return _write_sequence(Path(out), planar_scene(), planar_trajectory(frames), camera,
                               rate_hz, True, overwrite, description)
    return _write_sequence(Path(out), room_scene(), room_trajectory(frames), camera, rate_hz,
                           False, overwrite, description)
