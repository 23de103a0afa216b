"""Decompression bombs: a compressed image declaring too many pixels is refused undecoded."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

import msg_adapters.images as images
from msg_adapters import AdapterError, decode_compressed

CompressedImage = get_typestore(Stores.ROS2_JAZZY).types["sensor_msgs/msg/CompressedImage"]
Header = get_typestore(Stores.ROS2_JAZZY).types["std_msgs/msg/Header"]
Time = get_typestore(Stores.ROS2_JAZZY).types["builtin_interfaces/msg/Time"]


def _message(codec: str, image: np.ndarray):
    ok, encoded = cv2.imencode(f".{codec}", image)
    assert ok
    return CompressedImage(header=Header(stamp=Time(sec=0, nanosec=0), frame_id="c"),
                           format=codec, data=encoded.ravel())


@pytest.mark.parametrize("codec", ["png", "jpg"])
def test_declared_size_is_read_without_decoding(codec):
    msg = _message(codec, np.zeros((37, 91, 3), np.uint8))
    assert images.declared_size(msg.data) == (91, 37)


@pytest.mark.parametrize("codec", ["png", "jpg"])
def test_oversized_images_are_refused_before_decoding(codec, monkeypatch):
    msg = _message(codec, np.full((64, 80), 200, np.uint8))
    monkeypatch.setattr(images, "MAX_DECODED_PIXELS", 64 * 80 - 1)
    decodes = []
    monkeypatch.setattr(images.cv2, "imdecode", lambda *a: decodes.append(a))
    with pytest.raises(AdapterError, match="declares 80x64 pixels"):
        decode_compressed(msg)
    assert decodes == []
    monkeypatch.undo()
    assert decode_compressed(msg)[0].shape == (64, 80)


def test_other_codecs_and_garbage_have_no_declared_size():
    assert images.declared_size(np.frombuffer(b"GIF89a" + bytes(40), np.uint8)) is None
    assert images.declared_size(np.frombuffer(b"\xff\xd8\x00\x00", np.uint8)) is None
