"""Jazzy typestore messages the bag tools write: headers, CameraInfo, CompressedImage, poses,
and 3x3 matrices as std_msgs/Float64MultiArray; and camera intrinsics read from YAML.

Images themselves are built by ``msg_adapters.numpy_to_image``; this module only adds what
msg_adapters does not cover (it converts images and features, not calibration or poses).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from .errors import BagError
from .reader import jazzy_typestore

TYPES = jazzy_typestore().types
Header = TYPES["std_msgs/msg/Header"]


def stamp_from_ns(time_ns: int):
    return TYPES["builtin_interfaces/msg/Time"](sec=int(time_ns // 1_000_000_000),
                                                nanosec=int(time_ns % 1_000_000_000))


def header(time_ns: int, frame_id: str):
    return Header(stamp=stamp_from_ns(time_ns), frame_id=frame_id)


def header_ns(msg_header) -> int:
    return int(msg_header.stamp.sec) * 1_000_000_000 + int(msg_header.stamp.nanosec)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole calibration (plumb bob distortion) of a width x height camera."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rate_hz: float | None = None

    @property
    def K(self) -> np.ndarray:  # the usual name of the intrinsics matrix
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read intrinsics from a flat YAML (width, height, fx, fy, cx, cy, distortion, rate_hz,
    as ../shared/data/sequences/*/intrinsics.yaml) or a ROS camera_calibration YAML
    (image_width, image_height, camera_matrix.data, distortion_coefficients.data)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise BagError(f"{path}: cannot read camera YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise BagError(f"{path}: camera YAML must be a mapping, got {type(data).__name__}")
    try:
        if "camera_matrix" in data:
            k = [float(v) for v in data["camera_matrix"]["data"]]
            if len(k) != 9:
                raise BagError(f"{path}: camera_matrix.data must have 9 numbers, got {len(k)}")
            values = dict(width=int(data["image_width"]), height=int(data["image_height"]),
                          fx=k[0], fy=k[4], cx=k[2], cy=k[5],
                          distortion=data.get("distortion_coefficients", {}).get("data", ()))
        else:
            values = {key: data[key] for key in ("width", "height", "fx", "fy", "cx", "cy")}
            values["distortion"] = data.get("distortion", ())
            values["rate_hz"] = data.get("rate_hz")
        intrinsics = Intrinsics(
            width=int(values["width"]), height=int(values["height"]),
            fx=float(values["fx"]), fy=float(values["fy"]),
            cx=float(values["cx"]), cy=float(values["cy"]),
            distortion=tuple(float(v) for v in values["distortion"] or ()),
            rate_hz=None if values.get("rate_hz") is None else float(values["rate_hz"]))
    except KeyError as exc:
        raise BagError(f"{path}: camera YAML lacks the key {exc.args[0]!r} (expected width, "
                       "height, fx, fy, cx, cy or a ROS camera_calibration file)") from exc
    except (TypeError, ValueError) as exc:
        raise BagError(f"{path}: camera YAML has a malformed value ({exc})") from exc
    if intrinsics.width < 1 or intrinsics.height < 1 or intrinsics.fx <= 0 or \
            intrinsics.fy <= 0 or not all(map(math.isfinite, (intrinsics.cx, intrinsics.cy))):
        raise BagError(f"{path}: camera YAML has an impossible calibration {intrinsics}")
    return intrinsics


def camera_info(intrinsics: Intrinsics, msg_header):
    """sensor_msgs/CameraInfo of an unrectified camera with plumb-bob distortion."""
    k = intrinsics.K
    p = np.zeros((3, 4))
    p[:, :3] = k
    distortion = np.asarray(intrinsics.distortion or (0.0,) * 5, dtype=np.float64)
    roi = TYPES["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
    return TYPES["sensor_msgs/msg/CameraInfo"](
        header=msg_header,
        height=intrinsics.height, width=intrinsics.width, distortion_model="plumb_bob",
        d=distortion, k=k.reshape(-1), r=np.eye(3).reshape(-1), p=p.reshape(-1),
        binning_x=0, binning_y=0, roi=roi)


def compressed_image(image: np.ndarray, msg_header, codec: str = "jpeg", quality: int = 90):
    """sensor_msgs/CompressedImage as image_transport's compressed plugin writes it: format
    "<encoding>; <codec> compressed <bgr8|mono8>". ``image`` is HxW mono8 or HxWx3 RGB."""
    if codec not in ("jpeg", "png"):
        raise BagError(f"compressed images must be jpeg or png, got {codec!r}")
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise BagError(f"compressed images need mono8 or rgb8 pixels, got {image.dtype} "
                       f"with shape {image.shape}")
    colour = image.ndim == 3
    pixels = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if colour else image
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if codec == "jpeg" else []
    ok, encoded = cv2.imencode(".jpg" if codec == "jpeg" else ".png", pixels, params)
    if not ok:
        raise BagError(f"OpenCV could not encode a {image.shape} image as {codec}")
    fmt = f"rgb8; {codec} compressed bgr8" if colour else f"mono8; {codec} compressed mono8"
    cls = TYPES["sensor_msgs/msg/CompressedImage"]
    return cls(header=msg_header, format=fmt,
               data=np.asarray(encoded, dtype=np.uint8).reshape(-1))


def pose_stamped(rotation_quaternion_xyzw, position, msg_header):
    x, y, z, w = (float(v) for v in rotation_quaternion_xyzw)
    pose = TYPES["geometry_msgs/msg/Pose"](
        position=TYPES["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]),
                                                  z=float(position[2])),
        orientation=TYPES["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    return TYPES["geometry_msgs/msg/PoseStamped"](header=msg_header, pose=pose)


def matrix_message(matrix: np.ndarray):
    """A 2-D float64 array as std_msgs/Float64MultiArray (dims "rows", "cols"; row-major)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    rows, cols = matrix.shape
    dim = TYPES["std_msgs/msg/MultiArrayDimension"]
    layout = TYPES["std_msgs/msg/MultiArrayLayout"](
        dim=[dim(label="rows", size=rows, stride=rows * cols),
             dim(label="cols", size=cols, stride=cols)], data_offset=0)
    return TYPES["std_msgs/msg/Float64MultiArray"](layout=layout, data=matrix.reshape(-1))


def matrix_from_message(msg) -> np.ndarray:
    """Inverse of :func:`matrix_message` (honours data_offset and the row stride)."""
    dims = list(msg.layout.dim)
    if len(dims) != 2:
        raise BagError(f"expected a 2-D Float64MultiArray, got {len(dims)} dimensions")
    rows, cols = int(dims[0].size), int(dims[1].size)
    stride = int(dims[1].stride) if int(dims[1].stride) else cols
    data = np.asarray(msg.data, dtype=np.float64)[int(msg.layout.data_offset):]
    if data.size < (rows - 1) * stride + cols:
        raise BagError(f"Float64MultiArray holds {data.size} values, too few for {rows}x{cols}")
    return np.stack([data[r * stride:r * stride + cols] for r in range(rows)])
