"""Building messages of either flavour: rclpy classes or rosbags typestore classes.

Callers pass the message class they want (``msg_cls``); everything else the builder needs
(the header, time and point-field classes) is derived from it, so one code path serves both:

* rclpy classes (``sensor_msgs.msg.Image`` ...) describe their nested types in ``SLOT_TYPES``
  and store ``uint8[]`` as ``array.array('B')``;
* rosbags typestore classes are dataclasses that need every field, name nested types in their
  dataclass field annotations (e.g. ``'std_msgs__msg__Header'``, resolvable in the module that
  defines the class) and store ``uint8[]`` as a numpy uint8 array.

Nothing here imports rclpy unless a default (``msg_cls=None``) asks for the rclpy classes.
"""
from __future__ import annotations

import array
import dataclasses
import functools
import importlib
import re
import sys

import numpy as np

from .errors import AdapterError

_LIST_ANNOTATION = re.compile(r"^list\[(\w+)\]$")


def is_rosbags_class(msg_cls: type) -> bool:
    """rosbags message classes are dataclasses; rclpy ones are not."""
    return dataclasses.is_dataclass(msg_cls)


def default_rclpy_class(name: str) -> type:
    """``sensor_msgs.msg.<name>``, imported only when a caller relies on the default."""
    try:
        module = importlib.import_module("sensor_msgs.msg")
    except ImportError as exc:
        raise ImportError(
            f"msg_cls was not given and sensor_msgs (rclpy) cannot be imported ({exc}); "
            "pass msg_cls= a rosbags typestore class instead") from exc
    return getattr(module, name)


@functools.lru_cache(maxsize=256)  # builders ask once per message; classes never change
def nested_class(msg_cls: type, field_name: str) -> type:
    """The message class of ``msg_cls``'s field ``field_name`` (element class for lists)."""
    if is_rosbags_class(msg_cls):
        annotations = {field.name: field.type for field in dataclasses.fields(msg_cls)}
        type_name = str(annotations[field_name])
        list_match = _LIST_ANNOTATION.match(type_name)
        if list_match:
            type_name = list_match.group(1)
        return getattr(sys.modules[msg_cls.__module__], type_name)
    slot_index = list(msg_cls.get_fields_and_field_types()).index(field_name)
    slot = msg_cls.SLOT_TYPES[slot_index]
    element = getattr(slot, "value_type", slot)  # sequences wrap their element type
    module = importlib.import_module(".".join(element.namespaces))
    return getattr(module, element.name)


def header_fields(header) -> tuple[int, int, str]:
    """(stamp.sec, stamp.nanosec, frame_id) of a header of either flavour."""
    try:
        return int(header.stamp.sec), int(header.stamp.nanosec), str(header.frame_id)
    except (AttributeError, TypeError, ValueError) as exc:
        raise AdapterError(
            f"header: expected a std_msgs/Header (stamp.sec, stamp.nanosec, frame_id), "
            f"got {type(header).__name__}") from exc


def make_header(msg_cls: type, header=None):
    """A header of ``msg_cls``'s flavour: ``header`` itself, a converted copy, or a zero one.

    Converting lets bag tools pass a rosbags header to rclpy builders and vice versa.
    """
    header_cls = nested_class(msg_cls, "header")
    if header is not None and isinstance(header, header_cls):
        return header
    sec, nanosec, frame_id = (0, 0, "") if header is None else header_fields(header)
    time_cls = nested_class(header_cls, "stamp")
    return header_cls(stamp=time_cls(sec=sec, nanosec=nanosec), frame_id=frame_id)


def allocate_data(msg_cls: type, size: int) -> tuple[object, np.ndarray]:
    """Storage for a ``uint8[] data`` field of ``size`` bytes and a writable numpy view of it.

    Filling the view writes straight into the message's own storage, so building a message
    costs one copy of the payload and no intermediate buffers.
    """
    if is_rosbags_class(msg_cls):
        storage = np.empty(size, dtype=np.uint8)
        return storage, storage
    storage = array.array("B", b"\0") * size
    return storage, np.frombuffer(storage, dtype=np.uint8)


def construct(msg_cls: type, data, **fields):
    """``msg_cls(**fields)`` with ``data`` (from :func:`allocate_data`) attached without a copy.

    rclpy's constructor copies ``data``, and so does its setter unless the message checks its
    fields (then an array.array is kept as is): rclpy messages are built with rclpy's own
    ``check_fields=True`` and get ``data`` assigned afterwards. rosbags dataclasses need every
    field up front and keep the numpy array they are given.
    """
    if is_rosbags_class(msg_cls):
        return msg_cls(**fields, data=data)
    msg = msg_cls(check_fields=True, **fields)
    msg.data = data
    return msg


def data_view(data, field: str = "data") -> np.ndarray:
    """A flat uint8 view of a message's ``data`` (array.array, bytes, numpy); copies only lists."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise AdapterError(f"{field}: expected uint8 bytes, got a {data.dtype} array")
        return data.reshape(-1)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:
        pass
    try:
        return np.asarray(data, dtype=np.uint8).reshape(-1)
    except (TypeError, ValueError, OverflowError) as exc:
        raise AdapterError(f"{field}: not a byte sequence ({type(data).__name__}: {exc})") from exc
