"""Serialized ROS 2 messages (CDR, little endian), written without rclpy or rosbags.

ROS 2 serializes with XCDR1: a 4-byte encapsulation header (``00 01 00 00`` = CDR, little
endian), then every primitive aligned to its own size counted from the end of that header;
strings are a uint32 length (with the NUL) + bytes + NUL, sequences a uint32 count + elements.
rclpy publishes such bytes as they are (``Publisher.publish(bytes)``), so a large message built
here skips rclpy's Python-to-C conversion and the serialization copy; rosbag2 stores the same
bytes. Tests check every byte against rclpy's own ``serialize_message``.
"""
from __future__ import annotations

import struct

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
_HEADER = len(ENCAPSULATION_CDR_LE)


class CdrWriter:
    """Appends CDR primitives to a bytearray that starts with the encapsulation header."""

    def __init__(self):
        self.buffer = bytearray(ENCAPSULATION_CDR_LE)

    def _align(self, size: int) -> None:
        self.buffer += b"\0" * (-(len(self.buffer) - _HEADER) % size)

    def uint8(self, value: int) -> None:
        self.buffer.append(value)

    def bool(self, value: bool) -> None:
        self.buffer.append(1 if value else 0)

    def int32(self, value: int) -> None:
        self._align(4)
        self.buffer += struct.pack("<i", value)

    def uint32(self, value: int) -> None:
        self._align(4)
        self.buffer += struct.pack("<I", value)

    def string(self, value: str) -> None:
        # ROS strings are C strings: rclpy ends one at its first NUL, and so do we.
        encoded = value.encode().split(b"\0", 1)[0]
        self.uint32(len(encoded) + 1)
        self.buffer += encoded + b"\0"
