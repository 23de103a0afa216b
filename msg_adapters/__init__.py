"""sensor_msgs wire formats <-> numpy, and the features / matches layout in PointCloud2.

Pure Python + numpy + OpenCV: no torch, and rclpy only when a builder is left to default to
rclpy's message classes. Readers are duck-typed, so rclpy messages and rosbags messages both
work; builders take the class to build (``msg_cls``), see :mod:`msg_adapters.message_classes`.
Wire layout: docs/message_layout.md.
"""
from .errors import AdapterError
from .images import (
    compressed_to_numpy,
    decode_compressed,
    default_encoding,
    image_msg_to_extractor_input,
    image_to_numpy,
    numpy_to_image,
    pixel_format,
    to_extractor_input,
)
from .message_classes import make_header
from .pointclouds import (
    DESCRIPTOR_ENCODINGS,
    MARKER_PREFIX,
    FeaturesMessage,
    MatchesMessage,
    check_finite,
    features_to_cdr,
    features_to_pointcloud2,
    matches_to_pointcloud2,
    pointcloud2_to_features,
    pointcloud2_to_matches,
    read_markers,
)

__all__ = [
    "AdapterError", "DESCRIPTOR_ENCODINGS", "FeaturesMessage", "MARKER_PREFIX", "MatchesMessage",
    "check_finite", "compressed_to_numpy", "decode_compressed", "default_encoding",
    "features_to_cdr", "features_to_pointcloud2",
    "image_msg_to_extractor_input", "image_to_numpy", "make_header", "matches_to_pointcloud2",
    "numpy_to_image", "pixel_format", "pointcloud2_to_features", "pointcloud2_to_matches",
    "read_markers", "to_extractor_input",
]
