"""msg_adapters features / matches <-> PointCloud2, both message flavours, CDR cross-check."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma

rclpy_msgs = pytest.importorskip("sensor_msgs.msg")
rclpy_serialization = pytest.importorskip("rclpy.serialization")
std_msgs = pytest.importorskip("std_msgs.msg")

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
BagCloud = TYPESTORE.types[CLOUD_TYPE]
BagField = TYPESTORE.types["sensor_msgs/msg/PointField"]
BagHeader = TYPESTORE.types["std_msgs/msg/Header"]
BagTime = TYPESTORE.types["builtin_interfaces/msg/Time"]
FLAVOURS = {"rclpy": (rclpy_msgs.PointCloud2, rclpy_msgs.PointField),
            "rosbags": (BagCloud, BagField)}
DOC = Path(__file__).resolve().parents[1] / "docs" / "message_layout.md"
SMALL = settings(max_examples=15, deadline=None)


def rclpy_header(sec=1_700_000_000, nanosec=123_456_789, frame_id="camera_optical"):
    header = std_msgs.Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = sec, nanosec
    return header


def features(seed: int, count: int, dimension: int):
    rng = np.random.default_rng(seed)
    keypoints = (rng.random((count, 2)) * [1280, 720]).astype(np.float32)
    scores = rng.random(count).astype(np.float32)
    descriptors = rng.standard_normal((count, dimension)).astype(np.float32)
    descriptors /= np.maximum(np.linalg.norm(descriptors, axis=1, keepdims=True), 1e-6)
    return keypoints, scores, descriptors


sizes = {"seed": st.integers(0, 2**32 - 1), "count": st.integers(0, 40),
         "dimension": st.integers(1, 130)}


@pytest.mark.parametrize("flavour", sorted(FLAVOURS))
@SMALL
@given(**sizes)
def test_float32_features_round_trip_exactly(flavour, seed, count, dimension):
    msg_cls, field_cls = FLAVOURS[flavour]
    keypoints, scores, descriptors = features(seed, count, dimension)
    msg = ma.features_to_pointcloud2(keypoints, scores, descriptors, rclpy_header(), "A48",
                                     msg_cls=msg_cls, field_cls=field_cls)
    assert isinstance(msg, msg_cls) and isinstance(msg.fields[0], field_cls)
    assert [f.name for f in msg.fields[:5]] == ["x", "y", "z", "score", "descriptor"]
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (
        1, count, 16 + 4 * dimension, count * (16 + 4 * dimension))
    assert msg.is_dense and not msg.is_bigendian and len(msg.data) == msg.row_step
    unpacked = ma.pointcloud2_to_features(msg)
    np.testing.assert_array_equal(unpacked.keypoints, keypoints)
    np.testing.assert_array_equal(unpacked.scores, scores)
    np.testing.assert_array_equal(unpacked.descriptors, descriptors)
    assert unpacked.descriptors.shape == (count, dimension)
    assert (unpacked.variant, unpacked.descriptor_encoding) == ("A48", "float32")
    assert unpacked.stamp == (1_700_000_000, 123_456_789)
    assert unpacked.frame_id == "camera_optical"


@pytest.mark.parametrize("flavour", sorted(FLAVOURS))
@SMALL
@given(**sizes)
def test_int8_features_within_one_127th(flavour, seed, count, dimension):
    msg_cls, field_cls = FLAVOURS[flavour]
    keypoints, scores, descriptors = features(seed, count, dimension)
    msg = ma.features_to_pointcloud2(keypoints, scores, descriptors, None, "G128",
                                     encoding="int8", msg_cls=msg_cls, field_cls=field_cls)
    assert msg.point_step == 16 + dimension
    unpacked = ma.pointcloud2_to_features(msg)
    assert unpacked.descriptor_encoding == "int8" and unpacked.variant == "G128"
    assert unpacked.descriptors.dtype == np.float32
    assert unpacked.descriptors.shape == (count, dimension)
    assert np.all(np.abs(unpacked.descriptors - descriptors) <= 1 / 127)
    np.testing.assert_array_equal(unpacked.keypoints, keypoints)


def test_int8_extremes_map_to_plus_minus_127():
    descriptors = np.array([[1.0, -1.0, 0.0, 0.5 / 127, 1.0004]], np.float32)
    msg = ma.features_to_pointcloud2(np.zeros((1, 2)), [0.5], descriptors, None, "A48", "int8")
    stored = np.frombuffer(msg.data, np.int8)[16:]
    np.testing.assert_array_equal(stored, [127, -127, 0, 0, 127])


@pytest.mark.parametrize("flavour", sorted(FLAVOURS))
def test_zero_keypoints_is_a_valid_message(flavour):
    msg_cls, field_cls = FLAVOURS[flavour]
    msg = ma.features_to_pointcloud2(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 64)), None,
                                     "N64", msg_cls=msg_cls, field_cls=field_cls)
    assert msg.width == 0 and len(msg.data) == 0 and msg.point_step == 16 + 4 * 64
    unpacked = ma.pointcloud2_to_features(msg)
    assert unpacked.keypoints.shape == (0, 2) and unpacked.scores.shape == (0,)
    assert unpacked.descriptors.shape == (0, 64) and unpacked.variant == "N64"


def test_readers_follow_the_message_layout_not_ours():
    """A big-endian producer with its own field order and padding reads the same."""
    keypoints, scores, descriptors = features(7, 5, 3)
    record = np.dtype({"names": ["score", "descriptor", "y", "x"],
                       "formats": [">f4", (">f4", (3,)), ">f4", ">f4"],
                       "offsets": [0, 8, 24, 32], "itemsize": 40})
    points = np.zeros(5, record)
    points["x"], points["y"], points["score"] = keypoints[:, 0], keypoints[:, 1], scores
    points["descriptor"] = descriptors
    fields = [BagField(name=name, offset=record.fields[name][1], datatype=7,
                       count=3 if name == "descriptor" else 1) for name in record.names]
    fields.append(BagField(name="clidd:variant=T64", offset=0, datatype=2, count=0))
    msg = BagCloud(header=BagHeader(stamp=BagTime(sec=1, nanosec=2), frame_id="f"), height=1,
                   width=5, fields=fields, is_bigendian=True, point_step=40, row_step=200,
                   data=points.view(np.uint8), is_dense=True)
    unpacked = ma.pointcloud2_to_features(msg)
    np.testing.assert_array_equal(unpacked.keypoints, keypoints)
    np.testing.assert_array_equal(unpacked.scores, scores)
    np.testing.assert_array_equal(unpacked.descriptors, descriptors)
    assert unpacked.variant == "T64" and unpacked.stamp == (1, 2)
    assert unpacked.scores.dtype == np.float32 and unpacked.descriptors.dtype == np.float32


def test_float32_descriptors_are_views_of_the_message():
    msg = ma.features_to_pointcloud2(*features(1, 10, 32), None, "A48")
    assert np.shares_memory(ma.pointcloud2_to_features(msg).descriptors,
                            np.frombuffer(msg.data, np.uint8))


def matches(seed: int, count: int):
    rng = np.random.default_rng(seed)
    return ((rng.random((count, 2)) * 640).astype(np.float32),
            (rng.random((count, 2)) * 640).astype(np.float32),
            rng.random(count).astype(np.float32),
            rng.integers(0, 2**32, count, dtype=np.uint32),
            rng.integers(0, 2**32, count, dtype=np.uint32))


@pytest.mark.parametrize("flavour", sorted(FLAVOURS))
@SMALL
@given(seed=sizes["seed"], count=sizes["count"], nanosec=st.integers(0, 999_999_999))
def test_matches_round_trip_with_both_stamps(flavour, seed, count, nanosec):
    msg_cls, field_cls = FLAVOURS[flavour]
    keypoints0, keypoints1, confidence, indices0, indices1 = matches(seed, count)
    header0 = BagHeader(stamp=BagTime(sec=41, nanosec=nanosec), frame_id="left=optical")
    header1 = rclpy_header(sec=42, nanosec=7, frame_id="right")
    msg = ma.matches_to_pointcloud2(keypoints0, keypoints1, confidence, indices0, indices1,
                                    header0, header1, msg_cls=msg_cls, field_cls=field_cls)
    assert [f.name for f in msg.fields[:7]] == ["x0", "y0", "x1", "y1", "confidence", "idx0",
                                                "idx1"]
    assert [f.datatype for f in msg.fields[:7]] == [7] * 5 + [6] * 2
    assert msg.point_step == 28 and msg.width == count
    unpacked = ma.pointcloud2_to_matches(msg)
    for got, expected in zip((unpacked.keypoints0, unpacked.keypoints1, unpacked.confidence,
                              unpacked.indices0, unpacked.indices1),
                             (keypoints0, keypoints1, confidence, indices0, indices1),
                             strict=True):
        np.testing.assert_array_equal(got, expected)
    assert unpacked.indices0.dtype == np.uint32
    assert (unpacked.stamp0, unpacked.frame_id0) == ((41, nanosec), "left=optical")
    assert (unpacked.stamp1, unpacked.frame_id1) == ((42, 7), "right")


def assert_same_cloud(a, b):
    """Field-by-field equality of two PointCloud2 of any flavours."""
    assert (a.header.stamp.sec, a.header.stamp.nanosec, a.header.frame_id) == (
        b.header.stamp.sec, b.header.stamp.nanosec, b.header.frame_id)
    for name in ("height", "width", "is_bigendian", "point_step", "row_step", "is_dense"):
        assert getattr(a, name) == getattr(b, name), name
    assert [(f.name, f.offset, f.datatype, f.count) for f in a.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in b.fields]
    assert bytes(a.data) == bytes(b.data)


def wire_messages(flavour: str):
    msg_cls, field_cls = FLAVOURS[flavour]
    classes = {"msg_cls": msg_cls, "field_cls": field_cls}
    return [
        ma.features_to_pointcloud2(*features(3, 25, 48), rclpy_header(), "A48", **classes),
        ma.features_to_pointcloud2(*features(4, 9, 128), rclpy_header(), "U128", "int8",
                                   **classes),
        ma.features_to_pointcloud2(*features(5, 0, 64), rclpy_header(), "S64", **classes),
        ma.matches_to_pointcloud2(*matches(6, 17), rclpy_header(sec=1), rclpy_header(sec=2),
                                  **classes),
    ]


def test_rclpy_serialised_clouds_deserialise_equal_with_rosbags():
    for msg in wire_messages("rclpy"):
        cdr = rclpy_serialization.serialize_message(msg)
        decoded = TYPESTORE.deserialize_cdr(cdr, CLOUD_TYPE)
        assert_same_cloud(decoded, msg)
        assert ma.read_markers(decoded) == ma.read_markers(msg)


def test_rosbags_serialised_clouds_deserialise_equal_with_rclpy():
    for msg in wire_messages("rosbags"):
        cdr = TYPESTORE.serialize_cdr(msg, CLOUD_TYPE)
        decoded = rclpy_serialization.deserialize_message(bytes(cdr), rclpy_msgs.PointCloud2)
        assert_same_cloud(decoded, msg)
        if any(f.name == "descriptor" for f in msg.fields):
            ours, theirs = ma.pointcloud2_to_features(msg), ma.pointcloud2_to_features(decoded)
            np.testing.assert_array_equal(ours.descriptors, theirs.descriptors)
            assert ours.variant == theirs.variant


@SMALL
@given(**sizes, encoding=st.sampled_from(sorted(ma.DESCRIPTOR_ENCODINGS)),
       frame_id=st.text(max_size=12), sec=st.integers(-2**31, 2**31 - 1),
       nanosec=st.integers(0, 999_999_999))
def test_features_cdr_is_the_serialized_pointcloud(seed, count, dimension, encoding, frame_id,
                                                   sec, nanosec):
    """features_to_cdr == serialize(features_to_pointcloud2) for rclpy and rosbags, and the
    bytes equal rclpy's except for padding (which rclpy leaves uninitialised)."""
    inputs = features(seed, count, dimension)
    header = rclpy_header(sec, nanosec, frame_id)
    cdr = ma.features_to_cdr(*inputs, header, "E128", encoding)
    msg = ma.features_to_pointcloud2(*inputs, header, "E128", encoding)
    assert isinstance(cdr, bytes)
    # What rclpy itself sends for msg (its strings end at a NUL, as ROS strings do).
    sent = rclpy_serialization.deserialize_message(
        rclpy_serialization.serialize_message(msg), rclpy_msgs.PointCloud2)
    assert rclpy_serialization.deserialize_message(cdr, rclpy_msgs.PointCloud2) == sent
    assert_same_cloud(TYPESTORE.deserialize_cdr(cdr, CLOUD_TYPE), sent)
    assert len(cdr) == len(rclpy_serialization.serialize_message(msg))


def test_features_cdr_checks_its_inputs_like_the_message_builder():
    keypoints, scores, descriptors = features(1, 5, 48)
    with pytest.raises(ma.AdapterError, match="scores: 4 rows, expected 5"):
        ma.features_to_cdr(keypoints, scores[:4], descriptors, None, "A48")
    with pytest.raises(ma.AdapterError, match="encoding: 'float16'"):
        ma.features_to_cdr(keypoints, scores, descriptors, None, "A48", "float16")
    keypoints[0, 0] = np.nan
    with pytest.raises(ma.AdapterError, match="keypoints: contains NaN"):
        ma.features_to_cdr(keypoints, scores, descriptors, None, "A48")


def test_header_of_the_other_flavour_is_converted():
    bag_header = BagHeader(stamp=BagTime(sec=5, nanosec=6), frame_id="cam")
    msg = ma.features_to_pointcloud2(*features(0, 2, 4), bag_header, "A48")
    assert isinstance(msg.header, std_msgs.Header)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (5, 6, "cam")
    back = ma.make_header(BagCloud, msg.header)
    assert isinstance(back, BagHeader) and back.stamp.nanosec == 6


def good_features(**changes):
    arguments = dict(zip(("keypoints", "scores", "descriptors"), features(2, 4, 8),
                         strict=True))
    arguments.update(header=None, variant="A48")
    arguments.update(changes)
    return arguments


@pytest.mark.parametrize(("changes", "named"), [
    ({"encoding": "int4"}, "encoding"),
    ({"variant": ""}, "variant"),
    ({"keypoints": np.zeros((4, 3))}, "keypoints"),
    ({"keypoints": np.full((4, 2), np.nan)}, "keypoints"),
    ({"scores": np.zeros(3)}, "scores"),
    ({"scores": np.array(["a"] * 4)}, "scores"),
    ({"descriptors": np.zeros((4,))}, "descriptors"),
    ({"descriptors": np.zeros((4, 0))}, "descriptors"),
    ({"descriptors": np.full((4, 8), 1.5), "encoding": "int8"}, "descriptors"),
    ({"descriptors": np.full((4, 8), np.nan), "encoding": "int8"}, "descriptors"),
    ({"header": "camera"}, "header"),
])
def test_malformed_features_input_raises_naming_it(changes, named):
    with pytest.raises(ma.AdapterError, match=named):
        ma.features_to_pointcloud2(**good_features(**changes))


def test_malformed_matches_input_raises_naming_it():
    keypoints0, keypoints1, confidence, indices0, indices1 = matches(0, 5)
    headers = rclpy_header(sec=1), rclpy_header(sec=2)
    with pytest.raises(ma.AdapterError, match="indices0"):
        ma.matches_to_pointcloud2(keypoints0, keypoints1, confidence, -np.ones(5, int), indices1,
                                  *headers)
    with pytest.raises(ma.AdapterError, match="indices1"):
        ma.matches_to_pointcloud2(keypoints0, keypoints1, confidence, indices0,
                                  np.zeros(5, np.float32), *headers)
    with pytest.raises(ma.AdapterError, match="keypoints1"):
        ma.matches_to_pointcloud2(keypoints0, keypoints1[:4], confidence, indices0, indices1,
                                  *headers)
    with pytest.raises(ma.AdapterError, match="header"):
        ma.matches_to_pointcloud2(*matches(0, 5), None, headers[1])


def field_named(msg, name):
    return next(f for f in msg.fields if f.name == name)


def drop_field(name):
    return lambda msg: msg.fields.remove(field_named(msg, name))


def set_on_field(name, attribute, value):
    return lambda msg: setattr(field_named(msg, name), attribute, value)


@pytest.mark.parametrize(("damage", "named"), [
    (drop_field("x"), "'x'"),
    (drop_field("clidd:variant=A48"), "variant"),
    (set_on_field("score", "datatype", 8), "score"),
    (set_on_field("descriptor", "datatype", 5), "descriptor"),
    (set_on_field("descriptor", "count", 9), "descriptor"),
    (set_on_field("y", "count", 2), "'y'].count"),
    (set_on_field("x", "offset", 2**31), "'x'"),
    (lambda msg: setattr(msg, "row_step", 3), "row_step"),
    (lambda msg: setattr(msg, "width", 5), "row_step|data"),
    (lambda msg: setattr(msg, "height", 2), "data"),
    (lambda msg: setattr(msg, "data", msg.data[:-1]), "data"),
])
def test_malformed_features_cloud_raises_naming_the_field(damage, named):
    msg = ma.features_to_pointcloud2(**good_features(msg_cls=BagCloud, field_cls=BagField))
    damage(msg)
    with pytest.raises(ma.AdapterError, match=named):
        ma.pointcloud2_to_features(msg)


@pytest.mark.parametrize("stamp0", ["", "12", "12.5", "a.000000001", "1.0000000001"])
def test_malformed_stamp0_marker_raises(stamp0):
    msg = ma.matches_to_pointcloud2(*matches(1, 3), rclpy_header(sec=3, nanosec=4),
                                    rclpy_header(), msg_cls=BagCloud, field_cls=BagField)
    field_named(msg, "clidd:stamp0=3.000000004").name = f"clidd:stamp0={stamp0}"
    with pytest.raises(ma.AdapterError, match="stamp0"):
        ma.pointcloud2_to_matches(msg)


def test_the_documented_python_snippet_runs():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.DOTALL)
    assert len(blocks) == 1, "docs/message_layout.md should hold exactly one python block"
    exec(compile(blocks[0], str(DOC), "exec"), {"__name__": "message_layout_snippet"})
