"""msg_adapters images: Image/CompressedImage <-> numpy, and the extractor input mapping."""
from __future__ import annotations

import cv2
import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BagImage = TYPESTORE.types["sensor_msgs/msg/Image"]
BagCompressedImage = TYPESTORE.types["sensor_msgs/msg/CompressedImage"]
BagHeader = TYPESTORE.types["std_msgs/msg/Header"]
BagTime = TYPESTORE.types["builtin_interfaces/msg/Time"]
rclpy_msgs = pytest.importorskip("sensor_msgs.msg")

NAMED_ENCODINGS = ["mono8", "mono16", "rgb8", "bgr8", "rgba8", "bgra8", "rgb16", "bgr16",
                   "rgba16", "bgra16", "yuv422", "yuv422_yuy2",
                   "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8", "bayer_rggb16"]
CV_ENCODINGS = ["8UC1", "8UC3", "8UC4", "16UC1", "32FC1", "8SC2", "16SC3", "32SC1", "64FC1"]
ALL_ENCODINGS = NAMED_ENCODINGS + CV_ENCODINGS
SMALL = settings(max_examples=12, deadline=None)


def bag_header(sec=12, nanosec=345, frame_id="camera"):
    return BagHeader(stamp=BagTime(sec=sec, nanosec=nanosec), frame_id=frame_id)


@st.composite
def images_of(draw, encoding):
    """An array in ``encoding``'s layout with hypothesis-drawn size and contents."""
    dtype, channels = ma.pixel_format(encoding)
    height = draw(st.integers(1, 9))
    width = draw(st.integers(1, 9)) * (2 if "yuv" in encoding else 1)
    shape = (height, width) if channels == 1 else (height, width, channels)
    return draw(hnp.arrays(dtype, shape))


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-exact equality (NaN payloads included) of same-shape arrays."""
    return a.shape == b.shape and a.dtype == b.dtype and (
        np.ascontiguousarray(a).view(np.uint8) == np.ascontiguousarray(b).view(np.uint8)).all()


def wire_image(pixels: np.ndarray, encoding: str, pad: int, big_endian: bool, fill: int):
    """A rosbags Image built by hand (not by numpy_to_image): ``pad`` junk bytes after each row."""
    dtype = pixels.dtype.newbyteorder(">" if big_endian else "<")
    rows = np.ascontiguousarray(pixels, dtype=dtype).view(np.uint8).reshape(pixels.shape[0], -1)
    padded = np.full((rows.shape[0], rows.shape[1] + pad), fill, dtype=np.uint8)
    padded[:, : rows.shape[1]] = rows
    return BagImage(header=bag_header(), height=pixels.shape[0], width=pixels.shape[1],
                    encoding=encoding, is_bigendian=int(big_endian), step=padded.shape[1],
                    data=padded.reshape(-1))


@pytest.mark.parametrize("encoding", ALL_ENCODINGS)
def test_numpy_image_round_trip_every_encoding(encoding):
    @SMALL
    @given(pixels=images_of(encoding))
    def check(pixels):
        msg = ma.numpy_to_image(pixels, encoding, header=bag_header())
        assert (msg.encoding, msg.height, msg.width, msg.is_bigendian) == (
            encoding, pixels.shape[0], pixels.shape[1], 0)
        assert msg.header.frame_id == "camera" and msg.header.stamp.nanosec == 345
        assert same_bits(ma.image_to_numpy(msg), pixels)

    check()


@pytest.mark.parametrize("encoding", ALL_ENCODINGS)
def test_reads_padded_step_and_either_byte_order(encoding):
    @SMALL
    @given(pixels=images_of(encoding), pad=st.integers(0, 7), big_endian=st.booleans(),
           fill=st.integers(0, 255))
    def check(pixels, pad, big_endian, fill):
        assert same_bits(ma.image_to_numpy(wire_image(pixels, encoding, pad, big_endian, fill)),
                         pixels)

    check()


@pytest.mark.parametrize("encoding", ["mono8", "rgb8", "bgr8", "mono16"])
@pytest.mark.parametrize("pad", [0, 3])
def test_little_endian_images_are_views_of_msg_data(encoding, pad):
    dtype, channels = ma.pixel_format(encoding)
    pixels = np.arange(5 * 6 * channels, dtype=dtype).reshape((5, 6, channels)[:2 + (channels > 1)])
    msg = wire_image(pixels, encoding, pad, big_endian=False, fill=0)
    assert np.shares_memory(ma.image_to_numpy(msg), msg.data)
    rclpy_msg = ma.numpy_to_image(pixels, encoding)
    assert np.shares_memory(ma.image_to_numpy(rclpy_msg), np.frombuffer(rclpy_msg.data, np.uint8))


def test_big_endian_16_bit_reads_the_right_values():
    msg = BagImage(header=bag_header(), height=1, width=2, encoding="mono16", is_bigendian=1,
                   step=4, data=np.array([0x01, 0x02, 0xAB, 0xCD], dtype=np.uint8))
    np.testing.assert_array_equal(ma.image_to_numpy(msg), [[0x0102, 0xABCD]])


def test_default_encoding_from_dtype_and_channels():
    cases = {((4, 4), np.uint8): "mono8", ((4, 4), np.uint16): "mono16",
             ((4, 4), np.float32): "32FC1", ((4, 4, 3), np.uint8): "rgb8",
             ((4, 4, 4), np.uint8): "rgba8", ((4, 4, 3), np.uint16): "rgb16",
             ((4, 4, 2), np.int16): "16SC2"}
    for (shape, dtype), encoding in cases.items():
        assert ma.numpy_to_image(np.zeros(shape, dtype), msg_cls=BagImage).encoding == encoding


def rgb_mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Sample an RGB image the way a ``pattern`` (ROS name, e.g. "rggb") sensor would."""
    mosaic = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    for position, colour in enumerate(pattern):
        row, column = divmod(position, 2)
        mosaic[row::2, column::2] = rgb[row::2, column::2, "rgb".index(colour)]
    return mosaic


# cv_bridge's mapping: OpenCV names a pattern by its second row / column.
OPENCV_BAYER = {"rggb": cv2.COLOR_BayerBG2RGB, "bggr": cv2.COLOR_BayerRG2RGB,
                "gbrg": cv2.COLOR_BayerGR2RGB, "grbg": cv2.COLOR_BayerGB2RGB}


@pytest.mark.parametrize("pattern", sorted(OPENCV_BAYER))
@SMALL
@given(colour=st.tuples(*[st.integers(0, 255)] * 3), half_size=st.integers(3, 8))
def test_bayer_of_a_flat_colour_demosaics_back_to_it(pattern, colour, half_size):
    rgb = np.empty((2 * half_size, 2 * half_size, 3), np.uint8)
    rgb[:] = colour
    result = ma.to_extractor_input(rgb_mosaic(rgb, pattern), f"bayer_{pattern}8")
    assert result.shape == rgb.shape and result.dtype == np.uint8
    np.testing.assert_array_equal(result[2:-2, 2:-2], rgb[2:-2, 2:-2])


@pytest.mark.parametrize("pattern", sorted(OPENCV_BAYER))
@SMALL
@given(seed=st.integers(0, 2**32 - 1), half_size=st.integers(2, 10))
def test_bayer_matches_opencv_demosaic(pattern, seed, half_size):
    rng = np.random.default_rng(seed)
    mosaic8 = rng.integers(0, 256, (2 * half_size, 2 * half_size + 2), dtype=np.uint8)
    msg = wire_image(mosaic8, f"bayer_{pattern}8", pad=2, big_endian=False, fill=9)
    np.testing.assert_array_equal(ma.image_msg_to_extractor_input(msg),
                                  cv2.cvtColor(mosaic8, OPENCV_BAYER[pattern]))
    mosaic16 = rng.integers(0, 65536, mosaic8.shape, dtype=np.uint16)
    expected16 = np.rint(cv2.cvtColor(mosaic16, OPENCV_BAYER[pattern]) / 257.0)
    np.testing.assert_array_equal(ma.to_extractor_input(mosaic16, f"bayer_{pattern}16"),
                                  expected16)


@SMALL
@given(pixels=images_of("rgb8"))
def test_extractor_input_reorders_colour_to_rgb(pixels):
    bgr = pixels[..., ::-1].copy()
    np.testing.assert_array_equal(ma.to_extractor_input(bgr, "bgr8"), pixels)
    np.testing.assert_array_equal(ma.to_extractor_input(bgr, "8UC3"), pixels)
    alpha = np.full(pixels.shape[:2] + (1,), 77, np.uint8)
    np.testing.assert_array_equal(ma.to_extractor_input(np.dstack([pixels, alpha]), "rgba8"),
                                  pixels)
    np.testing.assert_array_equal(ma.to_extractor_input(np.dstack([bgr, alpha]), "bgra8"),
                                  pixels)
    assert ma.to_extractor_input(pixels, "rgb8") is pixels


@SMALL
@given(pixels=images_of("bgr16"))
def test_extractor_input_scales_16_bit_colour_by_1_over_257(pixels):
    expected = np.rint(pixels[..., ::-1] / 257.0).astype(np.uint8)
    np.testing.assert_array_equal(ma.to_extractor_input(pixels, "bgr16"), expected)
    assert ma.to_extractor_input(np.full((2, 2, 3), 65535, np.uint16), "rgb16").max() == 255


def test_extractor_input_passes_gray_through_and_casts_float64():
    for encoding, dtype in (("mono8", np.uint8), ("mono16", np.uint16), ("16UC1", np.uint16),
                            ("32FC1", np.float32)):
        gray = np.arange(12, dtype=dtype).reshape(3, 4)
        assert ma.to_extractor_input(gray, encoding) is gray
    as_float32 = ma.to_extractor_input(np.full((3, 4), 0.25), "64FC1")
    assert as_float32.dtype == np.float32 and (as_float32 == 0.25).all()


@SMALL
@given(pixels=images_of("yuv422"))
def test_yuv422_packings_agree_and_decode_gray(pixels):
    yuyv = pixels[..., ::-1].copy()  # UYVY byte pairs (U|V, Y) become (Y, U|V)
    np.testing.assert_array_equal(ma.to_extractor_input(pixels, "yuv422"),
                                  ma.to_extractor_input(yuyv, "yuv422_yuy2"))
    neutral = np.full(pixels.shape, 128, np.uint8)  # Y = 128, no chroma
    assert np.abs(ma.to_extractor_input(neutral, "yuv422").astype(int) - 128).max() <= 2


def compressed(image: np.ndarray, extension: str, image_format: str, flavour: str = "rclpy"):
    ok, encoded = cv2.imencode(extension, image)
    assert ok
    if flavour == "rclpy":
        msg = rclpy_msgs.CompressedImage(format=image_format)
        msg.data = encoded.tobytes()
        return msg
    return BagCompressedImage(header=bag_header(), format=image_format,
                              data=encoded.reshape(-1))


def smooth_rgb(height=48, width=64) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width]
    return np.dstack([xx * 4, yy * 5, (xx + yy) * 2]).astype(np.uint8)


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_compressed_png_decodes_exactly_in_the_announced_encoding(flavour):
    rgb = smooth_rgb()
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    cases = [(bgr, "png", bgr, "bgr8"),
             (bgr, "bgr8; png compressed bgr8", bgr, "bgr8"),
             (bgr, "rgb8; png compressed bgr8", rgb, "rgb8"),
             (rgb[..., 0], "mono8; png compressed mono8", rgb[..., 0], "mono8"),
             (bgr, "rgba8; png compressed bgr8", np.dstack([rgb, np.full(rgb.shape[:2], 255,
                                                                          np.uint8)]), "rgba8")]
    for encoded, image_format, expected, encoding in cases:
        array, decoded_encoding = ma.decode_compressed(
            compressed(encoded, ".png", image_format, flavour))
        assert decoded_encoding == encoding, image_format
        np.testing.assert_array_equal(array, expected, err_msg=image_format)
    depth = (np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) * 21)
    msg = compressed(depth, ".png", "mono16; png compressed mono16", flavour)
    np.testing.assert_array_equal(ma.compressed_to_numpy(msg), depth)
    np.testing.assert_array_equal(ma.image_msg_to_extractor_input(msg), depth)


def test_compressed_jpeg_decodes_close_to_the_original():
    rgb = smooth_rgb()
    msg = compressed(np.ascontiguousarray(rgb[..., ::-1]), ".jpg", "bgr8; jpeg compressed bgr8")
    extractor_input = ma.image_msg_to_extractor_input(msg)
    assert extractor_input.shape == rgb.shape and extractor_input.dtype == np.uint8
    assert np.abs(extractor_input.astype(int) - rgb).mean() < 3.0
    gray = compressed(rgb[..., 1], ".jpg", "jpeg")
    assert ma.decode_compressed(gray)[1] == "mono8"


def rclpy_image(**fields):
    msg = rclpy_msgs.Image(height=2, width=3, encoding="rgb8", step=9)
    msg.data = bytes(18)
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


@pytest.mark.parametrize(("fields", "named"), [
    ({"encoding": "rgb9"}, "encoding"),
    ({"encoding": "bäyer_rggb8"}, "encoding"),
    ({"encoding": ""}, "encoding"),
    ({"width": 0}, "width"),
    ({"height": 0}, "height"),
    ({"step": 8}, "step"),
    ({"data": bytes(17)}, "data"),
    ({"height": 4_000_000_000, "step": 9}, "data"),
])
def test_malformed_image_raises_naming_the_field(fields, named):
    with pytest.raises(ma.AdapterError, match=named):
        ma.image_to_numpy(rclpy_image(**fields))
    with pytest.raises(ma.AdapterError, match=named):
        ma.image_msg_to_extractor_input(rclpy_image(**fields))


@pytest.mark.parametrize(("array", "encoding", "named"), [
    (np.zeros((2, 3, 3), np.uint8), "mono8", "channels"),
    (np.zeros((2, 3), np.uint8), "rgb8", "channels"),
    (np.zeros((2, 3, 3), np.float32), "rgb8", "dtype"),
    (np.zeros((0, 3), np.uint8), "mono8", "empty"),
    (np.zeros((2, 3, 4, 1), np.uint8), "mono8", "shape"),
    (np.zeros((2, 3, 3), np.uint8), "nv12", "encoding"),
])
def test_numpy_to_image_refuses_a_mismatched_array(array, encoding, named):
    with pytest.raises(ma.AdapterError, match=named):
        ma.numpy_to_image(array, encoding)


def test_no_encoding_for_unrepresentable_arrays():
    with pytest.raises(ma.AdapterError, match="array"):
        ma.numpy_to_image(np.zeros((2, 2, 5), np.uint8))
    with pytest.raises(ma.AdapterError, match="array"):
        ma.numpy_to_image(np.zeros((2, 2), np.complex64))


@pytest.mark.parametrize(("array", "encoding", "named"), [
    (np.zeros((2, 3, 2), np.uint8), "yuv422", "width"),
    (np.zeros((2, 2), np.int16), "16SC1", "encoding"),
    (np.zeros((2, 2, 3), np.float32), "32FC3", "encoding"),
    (np.zeros((2, 2, 2), np.uint8), "8UC2", "encoding"),
])
def test_extractor_input_refuses_what_it_cannot_map(array, encoding, named):
    with pytest.raises(ma.AdapterError, match=named):
        ma.to_extractor_input(array, encoding)


@pytest.mark.parametrize(("image_format", "data", "named"), [
    ("jpeg", b"", "data"),
    ("jpeg", b"\xff\xd8 definitely not a jpeg", "data"),
    ("png", bytes(range(256)), "data"),
    ("16UC1; compressedDepth png", b"\x00" * 32, "format"),
])
def test_malformed_compressed_raises_naming_the_field(image_format, data, named):
    msg = rclpy_msgs.CompressedImage(format=image_format)
    msg.data = data
    with pytest.raises(ma.AdapterError, match=named):
        ma.compressed_to_numpy(msg)


def test_compressed_encoding_that_contradicts_the_data():
    msg = compressed(np.zeros((8, 8), np.uint16), ".png", "bgr8; png compressed bgr8")
    with pytest.raises(ma.AdapterError, match="format"):
        ma.compressed_to_numpy(msg)


def test_neither_image_nor_compressed():
    with pytest.raises(ma.AdapterError, match="msg"):
        ma.image_msg_to_extractor_input(object())


def test_adapter_error_is_a_value_error():
    assert issubclass(ma.AdapterError, ValueError)
