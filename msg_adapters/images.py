"""sensor_msgs/Image and sensor_msgs/CompressedImage <-> numpy, and the extractor's input.

Two steps, kept apart so each is lossless or clearly lossy:

1. :func:`image_to_numpy` is the wire layout as an array (like cv_bridge's "passthrough"):
   the encoding's own dtype and channel order, bayer images still mosaicked (HxW), yuv422
   still packed (HxWx2). It is a view of ``msg.data`` whenever the bytes are already in
   native order, padded rows included; only big-endian multi-byte data is copied.
2. :func:`to_extractor_input` turns such an array into what ``clidd_ros.Extractor`` takes:
   HxW uint8 / uint16 / float32 gray, or HxWx3 uint8 RGB (see its docstring for the mapping).
"""
from __future__ import annotations

import re

import cv2
import numpy as np

from .errors import AdapterError
from .message_classes import (
    allocate_data,
    construct,
    data_view,
    default_rclpy_class,
    make_header,
)

# encoding -> (dtype, channels) for the named encodings of sensor_msgs/image_encodings.
_NAMED_ENCODINGS: dict[str, tuple[str, int]] = {
    "mono8": ("u1", 1), "mono16": ("u2", 1),
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4),
    "rgb16": ("u2", 3), "bgr16": ("u2", 3), "rgba16": ("u2", 4), "bgra16": ("u2", 4),
    "yuv422": ("u1", 2), "uyvy": ("u1", 2), "yuv422_yuy2": ("u1", 2), "yuyv": ("u1", 2),
    **{f"bayer_{pattern}{bits}": ("u1" if bits == 8 else "u2", 1)
       for pattern in ("rggb", "bggr", "gbrg", "grbg") for bits in (8, 16)},
}
_CV_DEPTHS = {"8U": "u1", "8S": "i1", "16U": "u2", "16S": "i2", "32S": "i4", "32F": "f4",
              "64F": "f8"}
_CV_ENCODING = re.compile(r"^(8U|8S|16U|16S|32S|32F|64F)C([1-4])$")

# ROS names a bayer pattern by its first 2x2 block, OpenCV by the block starting at (1, 1).
_BAYER_TO_RGB = {"rggb": cv2.COLOR_BayerBG2RGB, "bggr": cv2.COLOR_BayerRG2RGB,
                 "gbrg": cv2.COLOR_BayerGR2RGB, "grbg": cv2.COLOR_BayerGB2RGB}
_YUV422_TO_RGB = {"yuv422": cv2.COLOR_YUV2RGB_UYVY, "uyvy": cv2.COLOR_YUV2RGB_UYVY,
                  "yuv422_yuy2": cv2.COLOR_YUV2RGB_YUY2, "yuyv": cv2.COLOR_YUV2RGB_YUY2}
# Channel order of the colour encodings, for picking the conversion to RGB.
_GRAY, _RGB, _BGR, _RGBA, _BGRA = "GRAY", "RGB", "BGR", "RGBA", "BGRA"


def pixel_format(encoding: str) -> tuple[np.dtype, int]:
    """(dtype, channels) of one pixel of ``encoding``; AdapterError for an unknown one."""
    if not isinstance(encoding, str):
        raise AdapterError(f"encoding: expected a string, got {encoding!r}")
    if encoding in _NAMED_ENCODINGS:
        dtype, channels = _NAMED_ENCODINGS[encoding]
        return np.dtype(dtype), channels
    cv_match = _CV_ENCODING.match(encoding)
    if cv_match:
        return np.dtype(_CV_DEPTHS[cv_match.group(1)]), int(cv_match.group(2))
    raise AdapterError(f"encoding: unknown encoding {encoding!r}")


def _channel_order(encoding: str, channels: int) -> str:
    """The order of colour channels, OpenCV's BGR(A) for the generic 8UC3/8UC4 names."""
    for prefix, order in (("rgba", _RGBA), ("bgra", _BGRA), ("rgb", _RGB), ("bgr", _BGR)):
        if encoding.startswith(prefix):
            return order
    return {1: _GRAY, 3: _BGR, 4: _BGRA}.get(channels, "")


def image_to_numpy(msg) -> np.ndarray:
    """The pixels of a sensor_msgs/Image as HxW (1 channel) or HxWxC, native byte order.

    Honours ``step`` (padded rows become a strided view) and ``is_bigendian``. The result is
    a view of ``msg.data`` (writable if that buffer is) except for big-endian multi-byte
    data, which is byte-swapped into a new array. Bayer data stays mosaicked and yuv422 stays
    packed (HxWx2); :func:`to_extractor_input` converts those.
    """
    encoding = msg.encoding
    dtype, channels = pixel_format(encoding)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise AdapterError(f"height/width: must be positive, got height={height} width={width}")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise AdapterError(
            f"step: {step} < width * bytes per pixel = {width} * {channels * dtype.itemsize} "
            f"= {row_bytes} for encoding {encoding!r}")
    data = data_view(msg.data)
    if data.size < step * height:
        raise AdapterError(
            f"data: {data.size} bytes < step * height = {step} * {height} = {step * height}")
    rows = data[: step * height].reshape(height, step)[:, :row_bytes]
    pixels = rows.view(dtype.newbyteorder(">" if msg.is_bigendian else "<"))
    if not pixels.dtype.isnative:
        pixels = pixels.astype(dtype)
    return pixels.reshape(height, width, channels) if channels > 1 else pixels


def default_encoding(array: np.ndarray) -> str:
    """The encoding :func:`numpy_to_image` picks: mono/rgb/rgba for 8 and 16 bit, else CV names.

    Three channels default to ``rgb8``/``rgb16`` (this package's colour order); pass
    ``encoding="bgr8"`` for arrays that came from OpenCV.
    """
    channels = 1 if array.ndim == 2 else array.shape[2]
    named = {("u1", 1): "mono8", ("u2", 1): "mono16", ("u1", 3): "rgb8", ("u1", 4): "rgba8",
             ("u2", 3): "rgb16", ("u2", 4): "rgba16"}
    code = f"{array.dtype.kind}{array.dtype.itemsize}"
    if (code, channels) in named:
        return named[code, channels]
    depth = {dtype: depth for depth, dtype in _CV_DEPTHS.items()}.get(code)
    if depth is None or not 1 <= channels <= 4:
        raise AdapterError(
            f"array: no image encoding for dtype {array.dtype} with {channels} channels")
    return f"{depth}C{channels}"


def _check_array_matches(array: np.ndarray, encoding: str) -> tuple[np.dtype, int]:
    """Raise unless ``array`` is HxW / HxWxC of the dtype and channel count ``encoding`` has."""
    dtype, channels = pixel_format(encoding)
    if array.ndim not in (2, 3):
        raise AdapterError(f"array: expected HxW or HxWxC, got shape {array.shape}")
    array_channels = 1 if array.ndim == 2 else array.shape[2]
    if array_channels != channels:
        raise AdapterError(f"array: {array_channels} channels (shape {array.shape}) but "
                           f"encoding {encoding!r} has {channels}")
    if (array.dtype.kind, array.dtype.itemsize) != (dtype.kind, dtype.itemsize):
        raise AdapterError(f"array: dtype {array.dtype} but encoding {encoding!r} needs {dtype}")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise AdapterError(f"array: empty image of shape {array.shape}")
    return dtype, channels


def numpy_to_image(array: np.ndarray, encoding: str | None = None, header=None,
                   msg_cls: type | None = None):
    """A sensor_msgs/Image holding ``array`` (little-endian, unpadded rows: one copy).

    ``encoding`` defaults to :func:`default_encoding`; ``msg_cls`` to rclpy's
    ``sensor_msgs.msg.Image`` (pass a rosbags typestore class for bag tools); ``header`` may be
    of either flavour, or None for a zero stamp and empty frame_id.
    """
    array = np.asarray(array)
    if encoding is None:
        encoding = default_encoding(array) if array.ndim in (2, 3) else "?"
    dtype, channels = _check_array_matches(array, encoding)
    msg_cls = msg_cls or default_rclpy_class("Image")
    height, width = array.shape[:2]
    pixel_bytes = np.ascontiguousarray(array, dtype=dtype.newbyteorder("<")).view(np.uint8)
    storage, view = allocate_data(msg_cls, pixel_bytes.size)
    view[:] = pixel_bytes.reshape(-1)
    return construct(msg_cls, storage, header=make_header(msg_cls, header), height=height,
                     width=width, encoding=encoding, is_bigendian=0,
                     step=width * channels * dtype.itemsize)


def _to_uint8(array: np.ndarray) -> np.ndarray:
    """16-bit to 8-bit by rounding v / 257, which maps 0..65535 onto 0..255 exactly."""
    return array if array.dtype == np.uint8 else cv2.convertScaleAbs(array, alpha=1.0 / 257.0)


def to_extractor_input(array: np.ndarray, encoding: str) -> np.ndarray:
    """Convert :func:`image_to_numpy`'s output (or a decoded image) to the extractor's input.

    The result is HxW uint8 / uint16 / float32 gray or HxWx3 uint8 RGB:

    * 1-channel uint8, uint16, float32 (mono8, mono16, 8UC1, 16UC1, 32FC1) pass through
      unchanged, no copy, no rescaling: scaling them is the Extractor's job (uint16 full
      scale 65535, float32 1.0 = white). 64FC1 is cast to float32; signed integers are refused.
    * rgb8 passes through; bgr8/8UC3, rgba8, bgra8/8UC4 are reordered to RGB (alpha dropped).
    * 16-bit colour (rgb16, bgr16, rgba16, bgra16, 16UC3, 16UC4) becomes 8-bit RGB, v / 257.
    * bayer_* is demosaicked with OpenCV to RGB (16-bit bayer then scaled by 1/257).
    * yuv422 (UYVY) and yuv422_yuy2 (YUYV) are converted with OpenCV to RGB (even width).
    """
    array = np.asarray(array)
    dtype, channels = _check_array_matches(array, encoding)
    if encoding.startswith("bayer_"):
        demosaicked = cv2.cvtColor(np.ascontiguousarray(array), _BAYER_TO_RGB[encoding[6:10]])
        return _to_uint8(demosaicked)
    if encoding in _YUV422_TO_RGB:
        if array.shape[1] % 2:
            raise AdapterError(f"width: yuv422 needs an even width, got {array.shape[1]}")
        return cv2.cvtColor(np.ascontiguousarray(array), _YUV422_TO_RGB[encoding])
    if channels == 1:
        pixels = array[:, :, 0] if array.ndim == 3 else array
        if dtype in (np.uint8, np.uint16, np.float32):
            return pixels
        if dtype == np.float64:
            return pixels.astype(np.float32)
        raise AdapterError(f"encoding: {encoding!r} ({dtype}) is not an extractor input; "
                           "expected uint8, uint16 or floating point gray")
    order = _channel_order(encoding, channels)
    if dtype not in (np.uint8, np.uint16) or order not in (_RGB, _BGR, _RGBA, _BGRA):
        raise AdapterError(f"encoding: {encoding!r} ({dtype}, {channels} channels) has no "
                           "RGB meaning for the extractor")
    pixels = _to_uint8(array)
    if order == _RGB:
        return pixels
    return cv2.cvtColor(pixels, getattr(cv2, f"COLOR_{order}2RGB"))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_png_chunks(data: np.ndarray, image_format: str) -> None:
    """Refuse a PNG with a chunk that claims more bytes than the data holds.

    OpenCV's PNG reader allocates a chunk's declared length before reading it, so a 100-byte
    message declaring a 4 GB chunk costs 4 GB (found by fuzz/fuzz_image.py).
    """
    buffer = memoryview(data)
    position = len(_PNG_SIGNATURE)
    while position + 8 <= len(buffer):
        length = int.from_bytes(buffer[position: position + 4], "big")
        if position + 12 + length > len(buffer):
            raise AdapterError(f"data: PNG chunk at byte {position} declares {length} bytes, "
                               f"more than the {len(buffer)} bytes of the image (format "
                               f"{image_format!r})")
        if buffer[position + 4: position + 8] == b"IEND":
            return
        position += 12 + length


# Decoded images larger than this are refused before decoding: a 300 KB PNG can declare
# 10000 x 10000 pixels (300 MB decoded). 64 MP is well above any camera stream (4K = 8.3 MP).
MAX_DECODED_PIXELS = 64 * 1024 * 1024
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def declared_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) a PNG (IHDR) or JPEG (SOF marker) declares, without decoding; None
    for other codecs or when the header is not found."""
    buffer = data.tobytes() if data.size < 64 else data[: 1 << 16].tobytes()
    if buffer.startswith(_PNG_SIGNATURE) and buffer[12:16] == b"IHDR" and len(buffer) >= 24:
        return int.from_bytes(buffer[16:20], "big"), int.from_bytes(buffer[20:24], "big")
    if not buffer.startswith(b"\xff\xd8"):
        return None
    position = 2
    while position + 9 <= len(buffer):
        if buffer[position] != 0xFF:
            return None
        marker = buffer[position + 1]
        if marker in _JPEG_SOF:
            height = int.from_bytes(buffer[position + 5: position + 7], "big")
            width = int.from_bytes(buffer[position + 7: position + 9], "big")
            return width, height
        position += 2 + int.from_bytes(buffer[position + 2: position + 4], "big")
    return None


def _check_declared_size(data: np.ndarray, image_format: str) -> None:
    size = declared_size(data)
    if size is not None and size[0] * size[1] > MAX_DECODED_PIXELS:
        raise AdapterError(f"data: the {image_format!r} header declares {size[0]}x{size[1]} "
                           f"pixels, more than the {MAX_DECODED_PIXELS} this decoder accepts")


def decode_compressed(msg) -> tuple[np.ndarray, str]:
    """Decode a sensor_msgs/CompressedImage; returns (array, encoding of that array).

    ``format`` is either a bare codec ("jpeg", "png", ...) or image_transport's
    "<original encoding>; <codec> compressed <transport encoding>" (e.g.
    "rgb8; jpeg compressed bgr8"). With an original encoding the array is converted back to
    it (channel order and count); a bare codec gives OpenCV's mono8/mono16/bgr8/bgra8, or
    for other depths a codec may hold (TIFF, HDR, PFM) the OpenCV name such as ``32FC1``.
    """
    image_format = msg.format
    if not isinstance(image_format, str):
        raise AdapterError(f"format: expected a string, got {image_format!r}")
    if "compresseddepth" in image_format.lower():
        raise AdapterError(f"format: {image_format!r}: compressedDepth is not supported")
    original = image_format.split(";")[0].strip() if ";" in image_format else None
    data = data_view(msg.data)
    if data.size == 0:
        raise AdapterError(f"data: empty compressed image (format {image_format!r})")
    if data[: len(_PNG_SIGNATURE)].tobytes() == _PNG_SIGNATURE:
        _check_png_chunks(data, image_format)
    _check_declared_size(data, image_format)
    decoded = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if decoded is None:
        raise AdapterError(
            f"data: {data.size} bytes do not decode as an image (format {image_format!r})")
    decoded_channels = 1 if decoded.ndim == 2 else decoded.shape[2]
    decoded_order = {1: _GRAY, 3: _BGR, 4: _BGRA}[decoded_channels]
    if original is None:
        if decoded.dtype not in (np.uint8, np.uint16):  # e.g. TIFF, HDR, PFM: name the depth
            return decoded, default_encoding(decoded)
        bits = 16 if decoded.dtype == np.uint16 else 8
        names = {_GRAY: f"mono{bits}", _BGR: f"bgr{bits}", _BGRA: f"bgra{bits}"}
        return decoded, names[decoded_order]
    dtype, channels = pixel_format(original)
    target_order = _channel_order(original, channels)
    if decoded.dtype != dtype or not target_order:
        raise AdapterError(f"format: {image_format!r} announces {original} but the data "
                           f"decodes to {decoded.dtype} with {decoded_channels} channels")
    if target_order != decoded_order:
        decoded = cv2.cvtColor(decoded, getattr(cv2, f"COLOR_{decoded_order}2{target_order}"))
    return decoded, original


def compressed_to_numpy(msg) -> np.ndarray:
    """The decoded pixels of a sensor_msgs/CompressedImage (see :func:`decode_compressed`)."""
    return decode_compressed(msg)[0]


def image_msg_to_extractor_input(msg) -> np.ndarray:
    """Image or CompressedImage (told apart by their ``format``/``encoding`` field) to the
    extractor's input, as :func:`to_extractor_input` documents."""
    if hasattr(msg, "format"):
        array, encoding = decode_compressed(msg)
    elif hasattr(msg, "encoding"):
        array, encoding = image_to_numpy(msg), msg.encoding
    else:
        raise AdapterError(
            f"msg: {type(msg).__name__} has neither 'encoding' (Image) nor 'format' "
            "(CompressedImage)")
    return to_extractor_input(array, encoding)
