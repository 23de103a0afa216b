"""Features and matches packed into sensor_msgs/PointCloud2 (layout: docs/message_layout.md).

Features: height 1, width N, little-endian, dense; fields ``x, y, z, score`` (FLOAT32; z is
always 0 so that RViz and Foxglove can draw the keypoints) then ``descriptor`` (count D,
FLOAT32, or INT8 holding round(127 * v)). Matches: fields ``x0, y0, x1, y1, confidence``
(FLOAT32), ``idx0, idx1`` (UINT32). What the points alone cannot say travels in *marker
fields*: PointFields with count 0, hence no bytes, named ``clidd:<key>=<value>``.

Readers use the message's own field offsets and point_step, not the layout written here, so
they accept any producer that names the fields the same way.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .cdr import CdrWriter
from .errors import AdapterError
from .message_classes import (
    allocate_data,
    construct,
    data_view,
    default_rclpy_class,
    header_fields,
    make_header,
    nested_class,
)

# sensor_msgs/PointField datatype constants (identical in every ROS distribution).
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_DATATYPE_DTYPES = {INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2", INT32: "i4",
                    UINT32: "u4", FLOAT32: "f4", FLOAT64: "f8"}
DESCRIPTOR_ENCODINGS = {"float32": FLOAT32, "int8": INT8}
INT8_SCALE = 127.0
# Unit-norm descriptors can exceed 1 by rounding error; more than this is a caller's bug.
_INT8_RANGE_TOLERANCE = 1e-3

MARKER_PREFIX = "clidd:"
_STAMP = re.compile(r"(-?[0-9]+)\.([0-9]{9})")
VARIANT_KEY, STAMP0_KEY, FRAME_ID0_KEY = "variant", "stamp0", "frame_id0"

FEATURE_FIELDS = ("x", "y", "z", "score")
MATCH_FLOAT_FIELDS = ("x0", "y0", "x1", "y1", "confidence")
MATCH_INDEX_FIELDS = ("idx0", "idx1")
_REAL, _INTEGER = "fiu", "iu"  # numpy dtype kinds accepted for float and index inputs


@dataclass(frozen=True)
class FeaturesMessage:
    """One features PointCloud2 unpacked. Arrays may be views of the message's data."""

    keypoints: np.ndarray  # (N, 2) float32, x then y, image pixels
    scores: np.ndarray  # (N,) float32
    descriptors: np.ndarray  # (N, D) float32, dequantised (v / 127) when sent as int8
    variant: str
    descriptor_encoding: str  # "float32" | "int8", as sent
    header: object  # the message's header: the source image's stamp and frame_id

    @property
    def stamp(self) -> tuple[int, int]:
        return int(self.header.stamp.sec), int(self.header.stamp.nanosec)

    @property
    def frame_id(self) -> str:
        return str(self.header.frame_id)


@dataclass(frozen=True)
class MatchesMessage:
    """One matches PointCloud2 unpacked. Frame 0 is the earlier (or left) image, frame 1 the
    current (or right) one, whose header the message carries."""

    keypoints0: np.ndarray  # (M, 2) float32
    keypoints1: np.ndarray  # (M, 2) float32
    confidence: np.ndarray  # (M,) float32
    indices0: np.ndarray  # (M,) uint32, row in frame 0's features message
    indices1: np.ndarray  # (M,) uint32, row in frame 1's features message
    stamp0: tuple[int, int]  # (sec, nanosec) of frame 0
    frame_id0: str
    header: object  # frame 1's header

    @property
    def stamp1(self) -> tuple[int, int]:
        return int(self.header.stamp.sec), int(self.header.stamp.nanosec)

    @property
    def frame_id1(self) -> str:
        return str(self.header.frame_id)


# ----------------------------------------------------------------------------- writing

def _as_rows(name: str, values, kinds: str, columns: int | None, rows: int | None) -> np.ndarray:
    """``values`` as a (rows,) or (rows, columns) array of a dtype kind in ``kinds``."""
    array = np.asarray(values)
    expected_ndim = 1 if columns is None else 2
    if array.ndim != expected_ndim or (columns not in (None, -1) and array.shape[1] != columns):
        shape = "(N,)" if columns is None else f"(N, {'D' if columns == -1 else columns})"
        raise AdapterError(f"{name}: expected shape {shape}, got {array.shape}")
    if rows is not None and array.shape[0] != rows:
        raise AdapterError(f"{name}: {array.shape[0]} rows, expected {rows} (one per keypoint)")
    if array.dtype.kind not in kinds:
        raise AdapterError(f"{name}: dtype {array.dtype}, expected a numeric kind in {kinds!r}")
    return array


def _require_finite(name: str, array: np.ndarray) -> None:
    """is_dense promises no invalid points, so NaN/inf coordinates are refused."""
    if array.size and not np.isfinite(array).all():
        raise AdapterError(f"{name}: contains NaN or infinite values")


def _field_rows(fields_spec, markers: dict[str, str]):
    """(record dtype, [(name, offset, datatype, count)]) of a cloud: the packed fields in
    ``fields_spec`` order, then the marker fields."""
    record_dtype = np.dtype([(name, "<" + dtype, shape) for name, dtype, shape in fields_spec])
    datatype_of = {dtype: datatype for datatype, dtype in _DATATYPE_DTYPES.items()}
    rows = [(name, record_dtype.fields[name][1], datatype_of[dtype], shape[0] if shape else 1)
            for name, dtype, shape in fields_spec]
    rows += [(f"{MARKER_PREFIX}{key}={value}", 0, UINT8, 0) for key, value in markers.items()]
    return record_dtype, rows


def _build_cloud(msg_cls: type | None, field_cls: type | None, header, fields_spec,
                 markers: dict[str, str], count: int, write_columns):
    """A dense 1xN little-endian PointCloud2 whose data ``write_columns(records)`` fills.

    ``fields_spec`` lists (name, numpy dtype, shape): () for a scalar, (D,) for a vector;
    fields are packed in that order.
    """
    msg_cls = msg_cls or default_rclpy_class("PointCloud2")
    field_cls = field_cls or nested_class(msg_cls, "fields")
    record_dtype, rows = _field_rows(fields_spec, markers)
    fields = [field_cls(name=name, offset=offset, datatype=datatype, count=count_)
              for name, offset, datatype, count_ in rows]
    storage, view = allocate_data(msg_cls, count * record_dtype.itemsize)
    write_columns(view.view(record_dtype))
    return construct(msg_cls, storage, header=make_header(msg_cls, header), height=1,
                     width=count, fields=fields, is_bigendian=False,
                     point_step=record_dtype.itemsize, row_step=count * record_dtype.itemsize,
                     is_dense=True)


def _cloud_cdr(header, fields_spec, markers: dict[str, str], count: int,
               write_columns) -> bytes:
    """The PointCloud2 of :func:`_build_cloud`, serialized (see msg_adapters.cdr)."""
    sec, nanosec, frame_id = (0, 0, "") if header is None else header_fields(header)
    record_dtype, rows = _field_rows(fields_spec, markers)
    size = count * record_dtype.itemsize
    writer = CdrWriter()
    writer.int32(sec)
    writer.uint32(nanosec)
    writer.string(frame_id)
    writer.uint32(1)  # height
    writer.uint32(count)  # width
    writer.uint32(len(rows))
    for name, offset, datatype, count_ in rows:
        writer.string(name)
        writer.uint32(offset)
        writer.uint8(datatype)
        writer.uint32(count_)
    writer.bool(False)  # is_bigendian
    writer.uint32(record_dtype.itemsize)  # point_step
    writer.uint32(size)  # row_step
    writer.uint32(size)  # data: its length, then the bytes
    prefix = len(writer.buffer)
    # One buffer for the whole message, shifted so that the records are 8-byte aligned.
    raw = np.empty(prefix + size + 1 + 8, np.uint8)
    shift = -(raw.ctypes.data + prefix) % 8
    buffer = raw[shift:shift + prefix + size + 1]
    buffer[:prefix] = np.frombuffer(writer.buffer, np.uint8)
    write_columns(buffer[prefix:prefix + size].view(record_dtype))
    buffer[-1] = 1  # is_dense
    return buffer.tobytes()


def quantise_int8(descriptors: np.ndarray) -> np.ndarray:
    """round(127 * v) as int8; components must lie in [-1, 1] (unit-norm descriptors do)."""
    # max/min rather than abs().max() and rounding in place: one float32 temporary in all.
    if descriptors.size and not max(descriptors.max(), -descriptors.min()) <= (
            1.0 + _INT8_RANGE_TOLERANCE):  # written so that NaN fails too
        raise AdapterError(
            f"descriptors: int8 encoding needs components in [-1, 1], got min "
            f"{descriptors.min()} max {descriptors.max()}")
    scaled = np.multiply(descriptors, INT8_SCALE, dtype=np.float32)
    np.rint(scaled, out=scaled)
    np.clip(scaled, -INT8_SCALE, INT8_SCALE, out=scaled)
    return scaled.astype(np.int8)


def features_to_pointcloud2(keypoints, scores, descriptors, header, variant: str,
                            encoding: str = "float32", msg_cls: type | None = None,
                            field_cls: type | None = None):
    """Pack N features into a PointCloud2 (see the module docstring and message_layout.md).

    keypoints (N, 2) float32 pixels, scores (N,), descriptors (N, D). ``header`` is the
    source image's header, of either flavour. ``msg_cls`` / ``field_cls`` default to rclpy's
    PointCloud2 / PointField; pass rosbags typestore classes to build a rosbags message.
    """
    return _build_cloud(msg_cls, field_cls, header,
                        *_features_layout(keypoints, scores, descriptors, variant, encoding))


def features_to_cdr(keypoints, scores, descriptors, header, variant: str,
                    encoding: str = "float32") -> bytes:
    """The PointCloud2 of :func:`features_to_pointcloud2`, already serialized: what
    ``Publisher.publish`` accepts as bytes and rosbag2 stores (one copy of the records in
    all, no rclpy message objects)."""
    return _cloud_cdr(header, *_features_layout(keypoints, scores, descriptors, variant,
                                                encoding))


def _features_layout(keypoints, scores, descriptors, variant: str, encoding: str):
    """Checked inputs as (fields_spec, markers, count, write_columns) for the builders."""
    if encoding not in DESCRIPTOR_ENCODINGS:
        raise AdapterError(f"encoding: {encoding!r}, expected one of {list(DESCRIPTOR_ENCODINGS)}")
    if not isinstance(variant, str) or not variant:
        raise AdapterError(f"variant: expected a non-empty string, got {variant!r}")
    keypoints = _as_rows("keypoints", keypoints, _REAL, 2, None)
    count = keypoints.shape[0]
    scores = _as_rows("scores", scores, _REAL, None, count)
    descriptors = _as_rows("descriptors", descriptors, _REAL, -1, count)
    dimension = descriptors.shape[1]
    if dimension == 0:
        raise AdapterError("descriptors: dimension D must be at least 1, got 0")
    _require_finite("keypoints", keypoints)
    _require_finite("scores", scores)
    descriptor_values = quantise_int8(descriptors) if encoding == "int8" else descriptors

    def write_columns(records: np.ndarray) -> None:
        if encoding == "float32":  # every field is a float32: fill rows of one float table
            table = records.view("<f4").reshape(count, 4 + dimension)
            table[:, 0:2] = keypoints
            table[:, 2] = 0.0
            table[:, 3] = scores
            table[:, 4:] = descriptor_values
            return
        records["x"] = keypoints[:, 0]
        records["y"] = keypoints[:, 1]
        records["z"] = 0.0
        records["score"] = scores
        records["descriptor"] = descriptor_values

    fields_spec = [(name, "f4", ()) for name in FEATURE_FIELDS]
    descriptor_dtype = _DATATYPE_DTYPES[DESCRIPTOR_ENCODINGS[encoding]]
    fields_spec.append(("descriptor", descriptor_dtype, (dimension,)))
    return fields_spec, {VARIANT_KEY: variant}, count, write_columns


def matches_to_pointcloud2(keypoints0, keypoints1, confidence, indices0, indices1,
                           header0, header1, msg_cls: type | None = None,
                           field_cls: type | None = None):
    """Pack M matches between frame 0 (earlier / left) and frame 1 (current / right).

    The message header is ``header1``; frame 0's stamp and frame_id travel in the
    ``clidd:stamp0=<sec>.<nanosec, 9 digits>`` and ``clidd:frame_id0=<frame_id>`` markers.
    """
    keypoints0 = _as_rows("keypoints0", keypoints0, _REAL, 2, None)
    count = keypoints0.shape[0]
    keypoints1 = _as_rows("keypoints1", keypoints1, _REAL, 2, count)
    confidence = _as_rows("confidence", confidence, _REAL, None, count)
    indices = {"idx0": _as_rows("indices0", indices0, _INTEGER, None, count),
               "idx1": _as_rows("indices1", indices1, _INTEGER, None, count)}
    for field_name, values in indices.items():
        if values.size and (values.min() < 0 or values.max() > np.iinfo(np.uint32).max):
            raise AdapterError(f"indices{field_name[-1]}: must fit uint32, got range "
                               f"[{values.min()}, {values.max()}]")
    _require_finite("keypoints0", keypoints0)
    _require_finite("keypoints1", keypoints1)
    sec0, nanosec0, frame_id0 = header_fields(header0)
    markers = {STAMP0_KEY: f"{sec0}.{nanosec0:09d}", FRAME_ID0_KEY: frame_id0}

    def write_columns(records: np.ndarray) -> None:
        records["x0"], records["y0"] = keypoints0[:, 0], keypoints0[:, 1]
        records["x1"], records["y1"] = keypoints1[:, 0], keypoints1[:, 1]
        records["confidence"] = confidence
        for name, values in indices.items():
            records[name] = values

    fields_spec = [(name, "f4", ()) for name in MATCH_FLOAT_FIELDS]
    fields_spec += [(name, "u4", ()) for name in MATCH_INDEX_FIELDS]
    return _build_cloud(msg_cls, field_cls, header1, fields_spec, markers, count, write_columns)


# ----------------------------------------------------------------------------- reading

def read_markers(msg) -> dict[str, str]:
    """The ``clidd:<key>=<value>`` marker fields of a PointCloud2, as {key: value}."""
    markers = {}
    for field in msg.fields:
        name = str(field.name)
        if name.startswith(MARKER_PREFIX) and "=" in name:
            key, value = name[len(MARKER_PREFIX):].split("=", 1)
            markers[key] = value
    return markers


def _records(msg) -> tuple[dict, np.ndarray, str]:
    """(fields by name, the points as a flat uint8 (N, point_step) array, byte order)."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height < 0 or width < 0 or point_step < 0:
        raise AdapterError(f"height/width/point_step: negative value in height={height} "
                           f"width={width} point_step={point_step}")
    if row_step < width * point_step:
        raise AdapterError(f"row_step: {row_step} < width * point_step = {width} * "
                           f"{point_step} = {width * point_step}")
    data = data_view(msg.data)
    if data.size < height * row_step:
        raise AdapterError(f"data: {data.size} bytes < height * row_step = {height} * "
                           f"{row_step} = {height * row_step}")
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * point_step]
    points = rows.reshape(height * width, point_step)  # copies only for padded rows
    fields = {str(field.name): field for field in msg.fields}
    return fields, points, ">" if msg.is_bigendian else "<"


def _column(fields: dict, points: np.ndarray, byte_order: str, name: str,
            allowed: tuple[int, ...], vector: bool = False) -> np.ndarray:
    """Field ``name`` of every point: (N,) for a scalar field, (N, count) for a vector one."""
    if name not in fields:
        raise AdapterError(f"fields: no field {name!r} (have {sorted(fields)})")
    field = fields[name]
    datatype, offset, count = int(field.datatype), int(field.offset), int(field.count)
    if datatype not in allowed:
        names = [_DATATYPE_DTYPES[d] for d in allowed]
        raise AdapterError(f"fields[{name!r}].datatype: {datatype}, expected one of {names} "
                           f"(PointField codes {list(allowed)})")
    dtype = np.dtype(byte_order + _DATATYPE_DTYPES[datatype])
    point_step = points.shape[1]
    if count < 1 or (count != 1 and not vector):
        raise AdapterError(f"fields[{name!r}].count: {count}, expected "
                           f"{'at least 1' if vector else '1'}")
    if offset < 0 or offset + count * dtype.itemsize > point_step:
        raise AdapterError(f"fields[{name!r}]: offset {offset} + count {count} x "
                           f"{dtype.itemsize} bytes does not fit point_step {point_step}")
    column = points[:, offset: offset + count * dtype.itemsize].view(dtype)
    if not dtype.isnative:
        column = column.astype(dtype.newbyteorder("="))
    return column if vector else column[:, 0]


def pointcloud2_to_features(msg) -> FeaturesMessage:
    """Unpack a features PointCloud2 written by :func:`features_to_pointcloud2` (either
    flavour). Scores and float32 descriptors are views of ``msg.data``."""
    fields, points, byte_order = _records(msg)
    x, y, scores = (_column(fields, points, byte_order, name, (FLOAT32,))
                    for name in ("x", "y", "score"))
    descriptors = _column(fields, points, byte_order, "descriptor",
                          (FLOAT32, INT8), vector=True)
    encoding = "int8" if descriptors.dtype == np.int8 else "float32"
    if encoding == "int8":
        descriptors = descriptors.astype(np.float32) * np.float32(1.0 / INT8_SCALE)
    variant = read_markers(msg).get(VARIANT_KEY)
    if not variant:
        raise AdapterError(f"fields: no '{MARKER_PREFIX}{VARIANT_KEY}=<name>' marker field; "
                           "cannot tell which variant produced the descriptors")
    return FeaturesMessage(keypoints=np.stack([x, y], axis=1), scores=scores,
                           descriptors=descriptors, variant=variant,
                           descriptor_encoding=encoding, header=msg.header)


def check_finite(message: FeaturesMessage | MatchesMessage) -> None:
    """AdapterError naming the first array of a decoded message that holds NaN or inf.

    The layout promises finite values (is_dense), but the readers do not check them, to stay
    views of the data; a consumer that computes with them (similarities, geometry) must, since
    a NaN makes every comparison with it false and so any result arbitrary.
    """
    names = (("keypoints", "scores", "descriptors") if isinstance(message, FeaturesMessage)
             else ("keypoints0", "keypoints1", "confidence"))
    for name in names:
        _require_finite(name, getattr(message, name))


def _parse_stamp(text: str | None) -> tuple[int, int]:
    # ASCII digits only: str.isdigit() also accepts e.g. '²', which int() refuses.
    parts = _STAMP.fullmatch(text or "")
    if parts is None:
        raise AdapterError(f"fields: marker '{MARKER_PREFIX}{STAMP0_KEY}' is {text!r}, "
                           "expected '<sec>.<nanosec, 9 digits>'")
    return int(parts.group(1)), int(parts.group(2))


def pointcloud2_to_matches(msg) -> MatchesMessage:
    """Unpack a matches PointCloud2 written by :func:`matches_to_pointcloud2`."""
    fields, points, byte_order = _records(msg)
    x0, y0, x1, y1, confidence = (_column(fields, points, byte_order, name, (FLOAT32,))
                                  for name in MATCH_FLOAT_FIELDS)
    indices0, indices1 = (_column(fields, points, byte_order, name, (UINT32,))
                          for name in MATCH_INDEX_FIELDS)
    markers = read_markers(msg)
    return MatchesMessage(keypoints0=np.stack([x0, y0], axis=1),
                          keypoints1=np.stack([x1, y1], axis=1), confidence=confidence,
                          indices0=indices0, indices1=indices1,
                          stamp0=_parse_stamp(markers.get(STAMP0_KEY)),
                          frame_id0=markers.get(FRAME_ID0_KEY, ""), header=msg.header)
