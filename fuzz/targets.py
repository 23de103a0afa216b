"""What the coverage-guided fuzzers check, shared with the corpus replay in pytest.

Each input is a CDR-serialised ROS 2 message, as a bag or the wire carries it, deserialised
with rosbags the way ``clidd-bag process`` reads bags (its reader turns any deserialisation
failure into a BagError, so such inputs are skipped here). The decoded message then goes
through msg_adapters; the only exception allowed out is AdapterError, and what converts must
have the documented layout. Anything else is a crash for the fuzzer and a failure in pytest.

Image inputs start with one selector byte: even = sensor_msgs/Image, odd = CompressedImage.
"""
from __future__ import annotations

import numpy as np
from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POINTCLOUD_TYPE = "sensor_msgs/msg/PointCloud2"


def _deserialize(data: bytes, msgtype: str):
    try:
        return TYPESTORE.deserialize_cdr(data, msgtype)
    except Exception:  # not a message: the bag reader reports these as a corrupt bag
        return None


def image_input(data: bytes) -> None:
    """One fuzz input through ``image_msg_to_extractor_input``."""
    if not data:
        return
    msg = _deserialize(data[1:], IMAGE_TYPES[data[0] & 1])
    if msg is None:
        return
    try:
        array = ma.image_msg_to_extractor_input(msg)
    except ma.AdapterError:
        return
    if array.ndim == 2:
        assert array.dtype in (np.uint8, np.uint16, np.float32), array.dtype
    else:
        assert array.ndim == 3 and array.shape[2] == 3 and array.dtype == np.uint8, array.shape
    if IMAGE_TYPES[data[0] & 1].endswith("/Image"):
        assert array.shape[:2] == (msg.height, msg.width), (array.shape, msg.height, msg.width)


def pointcloud_input(data: bytes) -> None:
    """One fuzz input through both PointCloud2 decoders (features and matches)."""
    msg = _deserialize(data, POINTCLOUD_TYPE)
    if msg is None:
        return
    try:
        features = ma.pointcloud2_to_features(msg)
    except ma.AdapterError:
        pass
    else:
        count = features.keypoints.shape[0]
        assert features.keypoints.shape == (count, 2) and features.scores.shape == (count,)
        assert features.descriptors.ndim == 2 and features.descriptors.shape[0] == count
        assert features.descriptors.dtype == np.float32 and features.variant
    try:
        matches = ma.pointcloud2_to_matches(msg)
    except ma.AdapterError:
        return
    count = matches.keypoints0.shape[0]
    assert matches.keypoints1.shape == (count, 2) and matches.indices0.shape == (count,)
    assert matches.indices0.dtype == np.uint32 and matches.indices1.dtype == np.uint32
    assert all(isinstance(v, int) for v in matches.stamp0), matches.stamp0
