"""Property-based fuzzing of msg_adapters' image readers (issue 10).

Every drawn sensor_msgs/Image or CompressedImage either converts to exactly the pixels an
independent reference decoding gives, or raises AdapterError naming a field: never another
exception. The strategies here are reused by test_fuzz_node.py (the same cases, over DDS).
Case counts are printed (``pytest -s``) and recorded in docs/reliability.md.
"""
from __future__ import annotations

import collections
import importlib.util
import re
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BagImage = TYPESTORE.types["sensor_msgs/msg/Image"]
BagCompressedImage = TYPESTORE.types["sensor_msgs/msg/CompressedImage"]
BagHeader = TYPESTORE.types["std_msgs/msg/Header"]
BagTime = TYPESTORE.types["builtin_interfaces/msg/Time"]

# The reference: sensor_msgs/image_encodings as (numpy dtype, channels), written out here
# independently of msg_adapters' own tables.
REFERENCE_FORMATS = {
    "mono8": ("u1", 1), "mono16": ("u2", 1), "rgb8": ("u1", 3), "bgr8": ("u1", 3),
    "rgba8": ("u1", 4), "bgra8": ("u1", 4), "rgb16": ("u2", 3), "bgr16": ("u2", 3),
    "rgba16": ("u2", 4), "bgra16": ("u2", 4), "yuv422": ("u1", 2), "uyvy": ("u1", 2),
    "yuv422_yuy2": ("u1", 2), "yuyv": ("u1", 2),
    **{f"bayer_{p}{b}": ("u1" if b == 8 else "u2", 1)
       for p in ("rggb", "bggr", "gbrg", "grbg") for b in (8, 16)},
    **{f"{depth}C{n}": (dtype, n)
       for depth, dtype in (("8U", "u1"), ("8S", "i1"), ("16U", "u2"), ("16S", "i2"),
                            ("32S", "i4"), ("32F", "f4"), ("64F", "f8")) for n in (1, 2, 3, 4)},
}
INVALID_ENCODINGS = ["", " ", "MONO8", "mono8 ", " mono8", "mono8\x00", "rgb 8", "8UC0", "8UC5",
                     "8uc1", "32FC", "bayer_rggb", "bayer_xyzw8", "ｍｏｎｏ８", "mono８",
                     "rgb8; jpeg", "nv12", "mono\u200b8", "🙂"]
HUGE = [2**16, 2**31 - 1, 2**31, 2**32 - 1]
HUGE_UNBOUNDED = [2**32, 2**40, 2**63, -1, -(2**31)]  # not representable in rclpy fields

OUTCOMES: collections.Counter = collections.Counter()


def header(sec: int = 3) -> object:
    return BagHeader(stamp=BagTime(sec=sec, nanosec=7), frame_id="camera")


def reference_pixels(encoding, height, width, step, data: bytes, big_endian):
    """What image_to_numpy must return, or None when the message is malformed."""
    if not isinstance(encoding, str) or encoding not in REFERENCE_FORMATS:
        return None
    code, channels = REFERENCE_FORMATS[encoding]
    dtype = np.dtype(code).newbyteorder(">" if big_endian else "<")
    row_bytes = width * channels * dtype.itemsize
    if height <= 0 or width <= 0 or step < row_bytes or len(data) < step * height:
        return None
    rows = [np.frombuffer(data[r * step: r * step + row_bytes], dtype=dtype)
            for r in range(height)]
    pixels = np.stack(rows).astype(dtype.newbyteorder("="))
    return pixels.reshape(height, width, channels) if channels > 1 else pixels.reshape(height,
                                                                                        width)


IMAGE_FAULTS = ("encoding: invalid", "encoding: any text", "height: 0", "width: 0",
                "height: huge", "width: huge", "step: short", "step: 0", "step: huge",
                "data: short", "data: any length", "is_bigendian: odd value")


@st.composite
def image_fields(draw, bounded: bool = False, sides: tuple[int, int] = (1, 9),
                 encodings: tuple[str, ...] = tuple(sorted(REFERENCE_FORMATS))):
    """Raw sensor_msgs/Image fields: a valid message with up to two faults applied.

    ``bounded`` keeps every integer within its ROS type (uint32, uint8), as rclpy demands;
    ``sides`` bounds the height and width and ``encodings`` the encoding of the valid message.
    """
    encoding = draw(st.sampled_from(encodings))
    height, width = draw(st.integers(*sides)), draw(st.integers(*sides))
    pad = draw(st.integers(0, 7))
    big_endian, extra = draw(st.integers(0, 1)), draw(st.integers(0, 5))
    huge = st.sampled_from(HUGE if bounded else HUGE + HUGE_UNBOUNDED)
    faults = draw(st.lists(st.sampled_from(IMAGE_FAULTS), max_size=2, unique=True))
    if "encoding: invalid" in faults:
        encoding = draw(st.sampled_from(INVALID_ENCODINGS))
    if "encoding: any text" in faults:
        encoding = draw(st.text(max_size=12))
    height = {"height: 0": 0, "height: huge": draw(huge)}.get(
        next((f for f in faults if f.startswith("height")), ""), height)
    width = {"width: 0": 0, "width: huge": draw(huge)}.get(
        next((f for f in faults if f.startswith("width")), ""), width)
    code, channels = REFERENCE_FORMATS.get(encoding, ("u1", 1))
    row_bytes = max(width, 0) * channels * np.dtype(code).itemsize
    step = {"step: short": max(row_bytes - draw(st.integers(1, 3)), 0), "step: 0": 0,
            "step: huge": draw(huge)}.get(
        next((f for f in faults if f.startswith("step")), ""), row_bytes + pad)
    if bounded:
        step = min(step, 2**32 - 1)
    length = max(step, 0) * max(height, 0) + extra
    if "data: short" in faults:
        length = max(length - extra - draw(st.integers(1, 8)), 0)
    if "data: any length" in faults:
        length = draw(st.integers(0, 600))
    length = min(length, 1 << 16)  # a huge declared size is never backed by data
    if "is_bigendian: odd value" in faults and not bounded:
        big_endian = draw(st.sampled_from([2, 255]))
    data = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).bytes(length)
    return types.SimpleNamespace(encoding=encoding, height=height, width=width, step=step,
                                 data=data, is_bigendian=big_endian)


def bag_image(fields) -> object:
    return BagImage(header=header(), height=fields.height, width=fields.width,
                    encoding=fields.encoding, is_bigendian=fields.is_bigendian,
                    step=fields.step, data=np.frombuffer(fields.data, np.uint8))


def check_extractor_input(array: np.ndarray, height: int, width: int) -> None:
    """The documented extractor input: HxW uint8/uint16/float32 gray or HxWx3 uint8 RGB."""
    assert array.shape[:2] == (height, width), array.shape
    if array.ndim == 2:
        assert array.dtype in (np.uint8, np.uint16, np.float32), array.dtype
    else:
        assert array.shape[2] == 3 and array.dtype == np.uint8, (array.shape, array.dtype)


def convert_image(fields, msg) -> str:
    """Run one Image through both adapter steps against the reference; the outcome's name."""
    expected = reference_pixels(fields.encoding, fields.height, fields.width, fields.step,
                                fields.data, fields.is_bigendian)
    try:
        pixels = ma.image_to_numpy(msg)
    except ma.AdapterError as exc:
        assert expected is None, f"valid message refused: {exc}"
        assert str(exc).split(":")[0] in ("encoding", "height/width", "step", "data"), str(exc)
        return "refused: " + str(exc).split(":")[0]
    assert expected is not None, "a malformed message was accepted"
    assert pixels.shape == expected.shape and pixels.dtype == expected.dtype
    assert np.array_equal(pixels, expected, equal_nan=pixels.dtype.kind == "f")
    try:
        extractor_input = ma.image_msg_to_extractor_input(msg)
    except ma.AdapterError:
        return "converted, not an extractor input"
    check_extractor_input(extractor_input, fields.height, fields.width)
    if fields.encoding in ("mono8", "mono16", "rgb8", "32FC1"):
        assert np.array_equal(extractor_input, expected, equal_nan=True)
    elif fields.encoding == "bgr8":
        assert np.array_equal(extractor_input, expected[:, :, ::-1])
    return "extractor input"


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(image_fields())
@example(types.SimpleNamespace(encoding="bayer_rggb8", height=1, width=1, step=1, data=b"\x01",
                               is_bigendian=0))
@example(types.SimpleNamespace(encoding="yuv422", height=1, width=2, step=4, data=bytes(4),
                               is_bigendian=1))
@example(types.SimpleNamespace(encoding="mono16", height=2, width=1, step=3, data=bytes(6),
                               is_bigendian=1))
def test_fuzzed_image_converts_exactly_or_raises_adapter_error(fields):
    OUTCOMES["image: " + convert_image(fields, bag_image(fields))] += 1


@settings(max_examples=150, deadline=None)
@given(image_fields(bounded=True))
def test_fuzzed_rclpy_image_converts_exactly_or_raises_adapter_error(fields):
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    msg = sensor_msgs.Image(height=fields.height, width=fields.width, step=fields.step,
                            is_bigendian=fields.is_bigendian)
    msg.encoding = fields.encoding  # rclpy checks the type, so any str goes in
    msg.data = fields.data
    OUTCOMES["rclpy image: " + convert_image(fields, msg)] += 1


@pytest.mark.parametrize("encoding", [None, 8, b"mono8", ["mono8"]])
def test_non_string_encoding_is_an_adapter_error(encoding):
    msg = types.SimpleNamespace(encoding=encoding, height=1, width=1, step=1, data=b"\0",
                                is_bigendian=0)
    with pytest.raises(ma.AdapterError, match="encoding"):
        ma.image_msg_to_extractor_input(msg)


# --------------------------------------------------------------------- compressed images

PNG_DEPTHS = {"u1": 8, "u2": 16}
FORMATS = ["", "jpeg", "png", "jpg", "PNG", "tiff", "webp", "bogus", "compressedDepth",
           "16UC1; compressedDepth png", "rgb8; jpeg compressed bgr8",
           "rgb8; png compressed bgr8", "bgr8; png compressed bgr8", "mono8; png compressed mono8",
           "mono16; png compressed mono16", "rgba8; png compressed bgra8", "bgr16; png",
           "32FC1; tiff compressed", "nonsense; png compressed bgr8", "; png", ";", "ｊｐｅｇ"]


@st.composite
def compressed_payloads(draw):
    """(format, data bytes, the pixels when the bytes are a lossless image else None)."""
    image_format = draw(st.one_of(st.sampled_from(FORMATS), st.text(max_size=24)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(["png", "jpeg", "truncated", "appended", "flipped", "random",
                                 "empty", "tiff_float", "hdr", "pfm", "tiff_int16"]))
    height, width = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    channels = draw(st.sampled_from([1, 3, 4]))
    code = draw(st.sampled_from(sorted(PNG_DEPTHS)))
    shape = (height, width) if channels == 1 else (height, width, channels)
    pixels = rng.integers(0, np.iinfo(code).max, shape, endpoint=True, dtype=code)
    if kind == "random":
        return image_format, rng.bytes(draw(st.integers(1, 300))), None
    if kind == "empty":
        return image_format, b"", None
    if kind in ("tiff_float", "hdr", "pfm", "tiff_int16"):  # codecs OpenCV also decodes
        extension = {"tiff_float": ".tiff", "hdr": ".hdr", "pfm": ".pfm",
                     "tiff_int16": ".tiff"}[kind]
        other = (rng.random((height, width, 3) if kind == "hdr" else (height, width)) * 100)
        other = other.astype(np.int16 if kind == "tiff_int16" else np.float32)
        return image_format, cv2.imencode(extension, other)[1].tobytes(), None
    if kind == "jpeg":
        pixels = pixels.astype(np.uint8) if channels != 4 else pixels[..., :3].astype(np.uint8)
        return image_format, cv2.imencode(".jpg", pixels)[1].tobytes(), None
    encoded = cv2.imencode(".png", pixels)[1].tobytes()
    if kind == "png":
        return image_format, encoded, pixels
    if kind == "appended":  # PNG decoders stop at IEND: trailing bytes are ignored
        return image_format, encoded + rng.bytes(draw(st.integers(1, 64))), pixels
    if kind == "truncated":
        return image_format, encoded[: draw(st.integers(1, len(encoded) - 1))], None
    damaged = bytearray(encoded)
    position = draw(st.integers(0, len(damaged) - 1))
    damaged[position] ^= draw(st.integers(1, 255))
    return image_format, bytes(damaged), None


def expected_decoded_encoding(image_format: str, pixels: np.ndarray) -> str | None:
    """For a lossless PNG of ``pixels``: the encoding decode_compressed must report, or None
    when it must refuse (an announced original that the data contradicts)."""
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    bits = PNG_DEPTHS[pixels.dtype.str[1:]]
    if "compresseddepth" in image_format.lower():
        return None
    if ";" not in image_format:
        return {1: f"mono{bits}", 3: f"bgr{bits}", 4: f"bgra{bits}"}[channels]
    original = image_format.split(";")[0].strip()
    if original not in REFERENCE_FORMATS:
        return None
    code, original_channels = REFERENCE_FORMATS[original]
    has_colour_order = original.startswith(("rgb", "bgr")) or original_channels in (1, 3, 4)
    if np.dtype(code) != pixels.dtype or not has_colour_order:
        return None
    return original


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(compressed_payloads())
@example(("jpeg", cv2.imencode(".tiff", np.ones((4, 4), np.float32))[1].tobytes(), None))
def test_fuzzed_compressed_image_decodes_or_raises_adapter_error(payload):
    image_format, data, pixels = payload
    msg = BagCompressedImage(header=header(), format=image_format,
                             data=np.frombuffer(data, np.uint8))
    try:
        decoded, encoding = ma.decode_compressed(msg)
    except ma.AdapterError as exc:
        assert str(exc).split(":")[0] in ("format", "data", "encoding"), str(exc)
        if pixels is not None:
            assert expected_decoded_encoding(image_format, pixels) is None, str(exc)
        OUTCOMES["compressed: refused: " + str(exc).split(":")[0]] += 1
        return
    dtype, channels = ma.pixel_format(encoding)  # the label must be a real encoding ...
    assert decoded.dtype == dtype, (encoding, decoded.dtype)  # ... that describes the array
    assert (1 if decoded.ndim == 2 else decoded.shape[2]) == channels, (encoding, decoded.shape)
    if pixels is not None:
        expected = expected_decoded_encoding(image_format, pixels)
        assert encoding == expected, (image_format, encoding, expected)
        if decoded.shape == pixels.shape:  # same channel count: only the order may change
            order = {"rgb": [2, 1, 0], "rgba": [2, 1, 0, 3]}.get(encoding.rstrip("0123456789"))
            assert np.array_equal(decoded, pixels if order is None else pixels[..., order])
    try:
        extractor_input = ma.image_msg_to_extractor_input(msg)
    except ma.AdapterError:
        OUTCOMES["compressed: decoded, not an extractor input"] += 1
        return
    check_extractor_input(extractor_input, *decoded.shape[:2])
    OUTCOMES["compressed: extractor input"] += 1


# --------------------------------------------------------- crashes found by fuzz/ (atheris)

FUZZ = Path(__file__).resolve().parents[1] / "fuzz"


def load_fuzz_targets():
    """fuzz/targets.py (not a package: the fuzz scripts import it from their folder)."""
    spec = importlib.util.spec_from_file_location("fuzz_targets", FUZZ / "targets.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


FUZZ_INPUTS = [(target, path) for target in ("image", "pointcloud")
               for path in [*sorted((FUZZ / "corpus" / target).iterdir()),
                            *sorted((FUZZ / "regressions").glob(f"{target}-*"))]]


@pytest.mark.parametrize("target,path", FUZZ_INPUTS, ids=lambda v: getattr(v, "name", v)[:20])
def test_fuzz_seeds_and_regressions_replay(target, path):
    """Every committed seed and every crash the fuzzers found (fuzz/regressions, named
    <target>-<what>) passes the targets' checks, quickly."""
    check = getattr(load_fuzz_targets(), f"{target}_input")
    start = time.perf_counter()
    check(path.read_bytes())
    assert time.perf_counter() - start < 5.0


def test_png_chunk_longer_than_the_data_is_refused_before_decoding():
    """fuzz/regressions/image-oom-png-chunk-length: 99 bytes of PNG whose IEND chunk declares
    4 GB made cv2.imdecode allocate 4 GB (39 s here) before failing."""
    targets = load_fuzz_targets()
    raw = (FUZZ / "regressions" / "image-oom-png-chunk-length").read_bytes()
    msg = targets.TYPESTORE.deserialize_cdr(raw[1:], targets.IMAGE_TYPES[1])
    with pytest.raises(ma.AdapterError, match="PNG chunk at byte 87 declares 4177526783 bytes"):
        ma.decode_compressed(msg)
    good = cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes()
    for cut in (len(good) - 1, 45):  # truncated inside a chunk: refused the same way
        msg = BagCompressedImage(header=header(), format="png",
                                 data=np.frombuffer(good[:cut], np.uint8))
        with pytest.raises(ma.AdapterError, match="PNG chunk"):
            ma.decode_compressed(msg)


def matches_cloud(stamp0: str):
    msg = ma.matches_to_pointcloud2(np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1), [0], [0],
                                    header(1), header(2), msg_cls=TYPESTORE.types[
                                        "sensor_msgs/msg/PointCloud2"],
                                    field_cls=TYPESTORE.types["sensor_msgs/msg/PointField"])
    for field in msg.fields:
        if field.name.startswith(ma.MARKER_PREFIX + "stamp0="):
            field.name = f"{ma.MARKER_PREFIX}stamp0={stamp0}"
    return msg


@settings(max_examples=100, deadline=None)
@given(st.one_of(st.from_regex(r"-?[0-9]{1,10}\.[0-9]{9}", fullmatch=True),
                 st.text(alphabet="-.0123456789²١٣", max_size=14), st.text(max_size=14)))
@example("--5.000000000")  # both were a ValueError from int(), not an AdapterError
@example("\u00b2.000000000")
def test_fuzzed_stamp0_marker_parses_or_raises_adapter_error(stamp0):
    msg = matches_cloud(stamp0)
    reference = re.fullmatch(r"(-?[0-9]+)\.([0-9]{9})", stamp0, flags=re.ASCII)
    try:
        decoded = ma.pointcloud2_to_matches(msg)
    except ma.AdapterError as exc:
        assert reference is None and "stamp0" in str(exc)
        OUTCOMES["stamp0 marker: refused"] += 1
        return
    assert reference is not None
    assert decoded.stamp0 == (int(reference.group(1)), int(reference.group(2)))
    OUTCOMES["stamp0 marker: parsed"] += 1


def test_zz_report_case_counts():
    """Runs last in this module: the case counts, for docs/reliability.md (pytest -s)."""
    total = sum(OUTCOMES.values())
    print(f"\nfuzz cases through msg_adapters: {total}")
    for outcome, count in sorted(OUTCOMES.items()):
        print(f"  {count:5d}  {outcome}")
    if total:  # every branch of the oracle was reached (absent when run one test at a time)
        assert OUTCOMES["image: extractor input"] and OUTCOMES["image: refused: data"]
        assert OUTCOMES["compressed: extractor input"] and OUTCOMES["compressed: refused: data"]
