"""Reading rosbag2 bags with rosbags: MCAP (plain, zstd or lz4 chunks) or sqlite3, metadata
versions up to 9, message types from the bag's own definitions or the Jazzy typestore.

Every failure the storage libraries can raise on a missing, truncated or corrupt bag (their
own error types, but also struct, zstd, lz4, sqlite3 and YAML errors) becomes a
:class:`BagError` naming the bag, at open time or while messages are read.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.typesys import Stores, get_typestore

from .errors import BagError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)


def jazzy_typestore():
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass(frozen=True)
class TopicSummary:
    name: str
    msgtype: str
    count: int  # as the bag's metadata states it


def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or "no details"
    return f"{type(exc).__name__}: {text}"


def _check_path(path: Path) -> None:
    if not path.exists():
        raise BagError(f"{path}: no such bag (expected a rosbag2 folder with metadata.yaml, "
                       "or a .mcap / .db3 file)")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            from .recover import recover_command  # recover writes bags: it imports this module

            command = recover_command(path)
            raise BagError(f"{path}: not a rosbag2 folder (metadata.yaml is missing; " + (
                f"{command})" if command else "and no single .mcap in it to recover a bag from)"))
    elif path.suffix not in (".mcap", ".db3"):
        raise BagError(f"{path}: not a rosbag2 bag (expected a folder with metadata.yaml, "
                       f"or a .mcap / .db3 file; ROS 1 .bag files are not supported)")


class BagReader:
    """An open rosbag2 bag; use :func:`open_bag`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        _check_path(self.path)
        try:
            self._reader = AnyReader([self.path], default_typestore=jazzy_typestore())
            self._reader.open()
        except Exception as exc:  # any storage-library failure is a bad bag
            raise BagError(f"{self.path}: cannot open bag ({_describe(exc)})") from exc
        self.connections: list[Connection] = list(self._reader.connections)
        self.typestore = self._reader.typestore
        try:
            self._validate()
        except BagError:
            self.close()
            raise

    def _validate(self) -> None:
        if not self.connections:
            raise BagError(f"{self.path}: the bag has no topics")
        if self.message_count == 0:
            raise BagError(f"{self.path}: the bag contains no messages")
        unknown = sorted({c.msgtype for c in self.connections
                          if c.msgtype not in self.typestore.types})
        if unknown:
            raise BagError(f"{self.path}: unknown message type(s) {', '.join(unknown)}: the bag "
                           "holds no definition for them and they are not ROS 2 Jazzy types")

    @property
    def message_count(self) -> int:
        return sum(c.msgcount for c in self.connections)

    @property
    def start_ns(self) -> int:
        return int(self._reader.start_time)

    @property
    def duration_ns(self) -> int:
        return max(0, int(self._reader.end_time) - int(self._reader.start_time) - 1)

    def topics(self) -> dict[str, TopicSummary]:
        summary: dict[str, TopicSummary] = {}
        for conn in self.connections:
            known = summary.get(conn.topic)
            count = conn.msgcount + (known.count if known else 0)
            summary[conn.topic] = TopicSummary(conn.topic, conn.msgtype, count)
        return summary

    def image_topics(self) -> list[str]:
        return sorted(t.name for t in self.topics().values() if t.msgtype in IMAGE_TYPES)

    def connections_for(self, topics: Iterable[str]) -> list[Connection]:
        wanted = set(topics)
        return [c for c in self.connections if c.topic in wanted]

    def select_image_topics(self, requested: Iterable[str] | None) -> list[str]:
        """The requested topics (each must exist and carry images), or all image topics."""
        topics = self.topics()
        if not requested:
            images = self.image_topics()
            if not images:
                listing = ", ".join(f"{t.name} ({t.msgtype})" for t in topics.values())
                raise BagError(f"{self.path}: no sensor_msgs/Image or CompressedImage topic "
                               f"in the bag (topics: {listing})")
            return images
        chosen = []
        for name in requested:
            if name not in topics:
                raise BagError(f"{self.path}: no topic {name!r} in the bag "
                               f"(topics: {', '.join(sorted(topics))})")
            if topics[name].msgtype not in IMAGE_TYPES:
                raise BagError(f"{self.path}: topic {name!r} is {topics[name].msgtype}, not "
                               "sensor_msgs/msg/Image or CompressedImage")
            chosen.append(name)
        return chosen

    def messages(self, connections: Iterable[Connection] = (), start: int | None = None
                 ) -> Iterator[tuple[Connection, int, bytes]]:
        """(connection, log time ns, serialized CDR) in time order, from log time ``start``
        on (MCAP: the chunks before it are not read); BagError on corrupt data."""
        try:
            yield from self._reader.messages(connections=list(connections), start=start)
        except Exception as exc:  # truncation/corruption surfaces here
            raise BagError(f"{self.path}: cannot read messages, the bag is truncated or "
                           f"corrupt ({_describe(exc)})") from exc

    def deserialize(self, raw: bytes, msgtype: str):
        try:
            return self._reader.deserialize(raw, msgtype)
        except Exception as exc:  # a corrupt payload in an intact chunk
            raise BagError(f"{self.path}: a {msgtype} message does not deserialize "
                           f"({_describe(exc)})") from exc

    def definition(self, conn: Connection) -> tuple[str, str]:
        """(message definition text, RIHS01 hash) for writing ``conn``'s type elsewhere."""
        msgdef = conn.msgdef.data if conn.msgdef.format != MessageDefinitionFormat.NONE \
            else self.typestore.generate_msgdef(conn.msgtype, ros_version=2)[0]
        digest = conn.digest or self.typestore.hash_rihs01(conn.msgtype)
        return msgdef, digest

    def close(self) -> None:
        if self._reader is not None:
            reader, self._reader = self._reader, None
            reader.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def open_bag(path: str | Path) -> BagReader:
    return BagReader(path)
