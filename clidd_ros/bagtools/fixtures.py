"""The committed fixture bags (bags/planar_flight, bags/textured_room, and the camera rigs
bags/stereo_room, bags/rig_room), rendered exactly.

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
    camera_in_world,
    default_camera,
    planar_scene,
    planar_trajectory,
    rig_extrinsics,
    room_pose,
    room_scene,
    room_trajectory,
    stereo_pairs,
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
POSE_TYPE = "geometry_msgs/msg/PoseStamped"

# name -> (description, frames, rate Hz); sized so that each bag stays under 5 MB.
FIXTURES = {
    "planar_flight": ("camera flying over a textured plane; homographies to frame 0", 20, 10.0),
    "textured_room": ("camera moving inside a room of textured planes; poses", 30, 10.0),
    "stereo_room": ("rectified stereo pair (0.12 m baseline) walking through the room; poses, "
                    "calibration with the baseline in P", 20, 10.0),
    "rig_room": ("four cameras, a front and a rear stereo pair (0.12 m baselines), walking "
                 "through the room, stamps 2 ms apart; poses, calibration, extrinsics", 10, 10.0),
}
# Rig fixtures: name -> (rig in render.scenes.rig_extrinsics, stamp offset of camera k in ns).
RIGS = {"stereo_room": ("stereo", 0), "rig_room": ("rig4", 2_000_000)}
RIG_FRAME = "rig"
RIG_POSE_TOPIC = "/rig/pose"


def rig_topic(camera: str, what: str) -> str:
    """A rig fixture's topic: /<camera>/image (mono8), /<camera>/camera_info, /<camera>/pose
    (world-from-camera, per frame), /<camera>/extrinsics (rig-from-camera, once)."""
    return f"/{camera}/{what}"


def _intrinsics(camera: Camera, rate_hz: float) -> m.Intrinsics:
    return m.Intrinsics(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy,
                        rate_hz=rate_hz)


def _write_sequence(out: Path, scene, poses: list[Pose], camera: Camera, rate_hz: float,
                    planar: bool, overwrite: bool, description: str) -> Path:
    """planar: also rgb8 images and the homography topic (the ground is scene.planes[0])."""
    intrinsics = _intrinsics(camera, rate_hz)
    image_cls = m.TYPES[IMAGE_TYPE]
    custom = {"generator": "clidd-bag generate (clidd_ros.bagtools.fixtures)",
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


def _rig_frames(name: str, frames: int, rate_hz: float):
    """Per frame k: [(camera, stamp ns, world-from-camera pose)] and the rig's pose at frame
    k's stamp. Camera j is exposed ``offset * j`` ns after the rig's stamp and rendered at the
    rig pose of that instant, so its pose is exact for its own stamp."""
    rig, offset_ns = RIGS[name]
    extrinsics = rig_extrinsics(rig)
    duration_ns = (frames - 1) * 1e9 / rate_hz

    def pose_at(t_ns: float):
        return room_pose(t_ns / duration_ns)  # a little past 1 for the last offsets

    for k in range(frames):
        t_ns = round(k * 1e9 / rate_hz)
        shots = [(camera, START_NS + t_ns + j * offset_ns,
                  camera_in_world(pose_at(t_ns + j * offset_ns), extrinsic))
                 for j, (camera, extrinsic) in enumerate(extrinsics.items())]
        yield shots, START_NS + t_ns, pose_at(t_ns)


def render_rig_frame(name: str, k: int, frames: int | None = None, width: int = 320,
                     height: int = 240) -> list[np.ndarray]:
    """The mono8 images of frame ``k`` of rig fixture ``name``, one per camera."""
    frames = FIXTURES[name][1] if frames is None else frames
    shots, _, _ = list(_rig_frames(name, frames, FIXTURES[name][2]))[k]
    camera, scene = default_camera(width, height), room_scene()
    return [_mono(scene, camera, pose) for _, _, pose in shots]


def _mono(scene, camera: Camera, pose: Pose) -> np.ndarray:
    return cv2.cvtColor(to_uint8(render(scene, camera, pose, SUPERSAMPLE)[0]), cv2.COLOR_RGB2GRAY)


def _write_rig(out: Path, name: str, frames: int, rate_hz: float, camera: Camera,
               overwrite: bool) -> Path:
    """Per camera: mono8 images, CameraInfo (rectified stereo: P[0, 3] = -fx * baseline for the
    right camera of a pair, as ROS stereo calibration writes it), ground-truth pose; the rig's
    pose; each camera's extrinsics once (rig-from-camera, a PoseStamped in frame ``rig``:
    standard types only, so `clidd-bag play` needs no tf2_msgs)."""
    rig, _ = RIGS[name]
    extrinsics = rig_extrinsics(rig)
    baselines = {right: float(np.linalg.norm(extrinsics[right].position
                                             - extrinsics[left].position))
                 for left, right in stereo_pairs(rig)}
    intrinsics = _intrinsics(camera, rate_hz)
    image_cls = m.TYPES[IMAGE_TYPE]
    scene = room_scene()
    custom = {"generator": "clidd-bag generate (clidd_ros.bagtools.fixtures)",
              "description": FIXTURES[name][0], "supersample": str(SUPERSAMPLE)}
    with BagWriter(out, overwrite=overwrite, custom_data=custom) as bag:
        rig_pose = bag.add_topic(RIG_POSE_TOPIC, POSE_TYPE)
        topics = {(cam, what): bag.add_topic(rig_topic(cam, what), msgtype)
                  for cam in extrinsics for what, msgtype in (
                      ("extrinsics", POSE_TYPE), ("image", IMAGE_TYPE),
                      ("camera_info", "sensor_msgs/msg/CameraInfo"), ("pose", POSE_TYPE))}
        for cam, pose in extrinsics.items():
            bag.write_message(topics[cam, "extrinsics"], START_NS, m.pose_stamped(
                rotation_to_quaternion(pose.rotation), pose.position,
                m.header(START_NS, RIG_FRAME)))
        for shots, t_ns, body in _rig_frames(name, frames, rate_hz):
            bag.write_message(rig_pose, t_ns, m.pose_stamped(
                rotation_to_quaternion(body.rotation), body.position,
                m.header(t_ns, WORLD_FRAME)))
            for cam, stamp_ns, pose in shots:
                head = m.header(stamp_ns, f"{cam}_optical")
                bag.write_message(topics[cam, "image"], stamp_ns, numpy_to_image(
                    _mono(scene, camera, pose), "mono8", head, msg_cls=image_cls))
                info = m.camera_info(intrinsics, head)
                if cam in baselines:  # rectified pair: baseline along the left camera's x
                    info.p[3] = -camera.fx * baselines[cam]
                bag.write_message(topics[cam, "camera_info"], stamp_ns, info)
                bag.write_message(topics[cam, "pose"], stamp_ns, m.pose_stamped(
                    rotation_to_quaternion(pose.rotation), pose.position,
                    m.header(stamp_ns, WORLD_FRAME)))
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
    if name in RIGS and RIGS[name][1] * 1e-9 * 4 >= 0.5 / rate_hz:
        raise ValueError(f"rate {rate_hz} Hz is too high for {name}'s stamp offsets")
    camera = default_camera(width, height)
    if name in RIGS:
        return _write_rig(Path(out), name, frames, rate_hz, camera, overwrite)
    if name == "planar_flight":
        return _write_sequence(Path(out), planar_scene(), planar_trajectory(frames), camera,
                               rate_hz, True, overwrite, description)
    return _write_sequence(Path(out), room_scene(), room_trajectory(frames), camera, rate_hz,
                           False, overwrite, description)
