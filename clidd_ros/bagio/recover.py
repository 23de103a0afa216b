"""Recovering the bag of a writer that died before it closed (``clidd-bag recover``), as
``ros2 bag reindex`` does for rosbag2's own bags.

A :class:`~clidd_ros.bagio.BagWriter` killed by SIGKILL, the OOM killer or a power loss leaves
its partial folder ``.<name>.partial-*/<name>/<name>.mcap``: the MCAP records handed to the disk
so far, perhaps a last record cut off in the middle, and no summary, footer or metadata.yaml,
without which no reader opens it. Recovery streams the records with mcap's stream reader,
stops at the first one that is cut off or does not decode, and writes every message before it
into a new bag; the bytes after that point, and messages of channels without a ROS 2 schema,
are counted in the report.
"""
from __future__ import annotations

import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, DataEnd, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.interfaces import Connection
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from .errors import BagError
from .writer import BagWriter

PARTIAL_FOLDER = re.compile(r"\.(?P<name>.+)\.partial-[^.]+")  # BagWriter's mkdtemp prefix


@dataclass
class Recovery:
    """What :func:`recover` read, kept and dropped."""

    source: Path  # the MCAP file read
    output: Path  # the recovered bag
    counts: dict[str, int] = field(default_factory=dict)  # messages kept per topic
    source_bytes: int = 0
    kept_bytes: int = 0  # the source up to the end of its last whole record
    stopped_by: str | None = None  # why reading ended before the MCAP footer
    unusable: dict[str, int] = field(default_factory=dict)  # topic -> messages dropped
    removed: Path | None = None  # the partial folder, deleted once the bag was written

    def lines(self) -> list[str]:
        total = sum(self.counts.values())
        lines = [f"recovered {self.output}: {total} messages (" + ", ".join(
            f"{topic} {count}" for topic, count in self.counts.items()) + ")"]
        torn = self.source_bytes - self.kept_bytes
        if self.stopped_by is None:
            lines.append(f"  read {self.source} to the end of its data")
        elif torn:
            lines.append(f"  read {self.source} up to byte {self.kept_bytes} of "
                         f"{self.source_bytes}: dropped a torn last record of {torn} bytes "
                         f"({self.stopped_by})")
        else:
            lines.append(f"  read all {self.source_bytes} bytes of {self.source}: its writer "
                         "never closed it, but no record is cut off")
        for topic, count in self.unusable.items():
            lines.append(f"  dropped {count} messages of {topic}: no ROS 2 (CDR) schema or "
                         "channel for them in the MCAP")
        if self.removed is not None:
            lines.append(f"  removed the partial folder {self.removed}")
        return lines


class _CutOff(Exception):
    """The file ends inside a record."""


class _WholeReads:
    """The MCAP file as mcap's stream reader sees it. Its own reads return what the file
    holds, so a record cut off by the kill would come back shortened, as if whole; here a read
    the file cannot fill raises instead."""

    def __init__(self, file):
        self.file = file

    def read(self, size: int = -1) -> bytes:
        data = self.file.read(size)
        if 0 < size != len(data):
            raise _CutOff("the file ends inside a record")
        return data


def _locate(path: Path) -> tuple[Path, Path | None]:
    """(the MCAP to read, the output when none is named: None = one must be named)."""
    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix != ".mcap":
            raise BagError(f"{path}: not an MCAP file (recover reads the .mcap of a partial "
                           "folder or of a bag folder without metadata.yaml)")
        return path, None
    if (path / "metadata.yaml").is_file():
        raise BagError(f"{path}: has a metadata.yaml, so it is a complete bag; nothing to "
                       "recover (clidd-bag info reads it)")
    partial = PARTIAL_FOLDER.fullmatch(path.name)
    folder = path / partial["name"] if partial else path
    mcaps = sorted(folder.glob("*.mcap"))
    if len(mcaps) != 1:
        raise BagError(f"{path}: expected one .mcap file in {folder}, found {len(mcaps)}")
    if partial:  # the bag the writer was making
        return mcaps[0], path.parent / partial["name"]
    # In place, as ros2 bag reindex does, where nothing but the MCAP would be replaced.
    return mcaps[0], path if list(path.iterdir()) == mcaps else None


def recover_command(path: Path) -> str | None:
    """The ``clidd-bag recover`` command that makes a bag of the folder ``path`` (which has no
    metadata.yaml), with where it writes; None where recover would refuse it."""
    inside = PARTIAL_FOLDER.fullmatch(path.parent.name)
    if inside and inside["name"] == path.name:
        # the bag folder inside a writer's partial folder: recovered in place it would stay
        # in the hidden folder the next run deletes, so recover the partial folder itself
        path = path.parent
    try:
        _, output = _locate(path)
    except BagError:
        return None
    if output is None:
        return f"`clidd-bag recover {path} --output NEW_BAG` writes a bag from its MCAP"
    return f"`clidd-bag recover {path}` writes the bag {output} from its MCAP"


def _add_topic(bag: BagWriter, typestore, channel: Channel, schema: Schema) -> Connection:
    """The connection of a rosbag2 MCAP channel, with the hash of the bag's own definition."""
    try:
        msgdef = schema.data.decode()
        types = get_types_from_idl(msgdef) if schema.encoding == "ros2idl" else \
            get_types_from_msg(msgdef, schema.name)
        typestore.register(types)
        digest = typestore.hash_rihs01(schema.name)
    except Exception as exc:  # rosbags' parser errors have no common base
        raise BagError(f"{channel.topic}: the {schema.name} definition in the bag does not "
                       f"parse ({type(exc).__name__}: {exc})") from exc
    qos = parse_qos(channel.metadata.get("offered_qos_profiles", "[]"))
    return bag.add_topic(channel.topic, schema.name, msgdef=msgdef, rihs01=digest, qos=qos)


def recover(path: str | Path, output: str | Path | None = None, overwrite: bool = False,
            keep_partial: bool = False) -> Recovery:
    """Write the readable messages of the MCAP at ``path`` (a writer's partial folder, a bag
    folder without metadata.yaml, or a .mcap file) into the bag ``output``.

    ``output`` defaults to the bag a partial folder was meant to become (the partial folder is
    deleted afterwards unless ``keep_partial``), or to the bag folder itself when it holds
    nothing but the MCAP. BagError when nothing can be recovered; then nothing is written.
    """
    path = Path(path)
    source, default = _locate(path)
    if output is None and default is None:
        raise BagError(f"{path}: name the recovered bag with --output (recovering in place "
                       "needs a folder that holds nothing but the .mcap)")
    in_place = output is None and default == path
    try:
        file = source.open("rb")
    except OSError as exc:
        raise BagError(f"{source}: cannot read it ({exc})") from exc
    result = Recovery(source, Path(output) if output is not None else default,
                      source_bytes=source.stat().st_size)
    with file, BagWriter(
            result.output, overwrite=overwrite or in_place,
            custom_data={"recovered_from": source.name}) as bag:
        _copy_records(file, bag, result)
        result.counts = dict(bag.counts)
        if not sum(result.counts.values()):
            raise BagError(f"{source}: no message could be recovered (the writer died before "
                           "it saved its first chunk)")
    if PARTIAL_FOLDER.fullmatch(path.name) and not keep_partial:
        shutil.rmtree(path)
        result.removed = path
    return result


def _copy_records(file, bag: BagWriter, result: Recovery) -> None:
    """Every message of ``file`` up to its first unreadable record into ``bag``."""
    typestore = get_typestore(Stores.EMPTY)  # filled with the bag's own definitions
    schemas: dict[int, Schema] = {}
    connections: dict[int, Connection] = {}
    unusable: dict[int, str] = {}  # channel id -> topic
    records = StreamReader(_WholeReads(file)).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except Exception as exc:  # a torn or corrupt record: nothing after it is readable
            if result.kept_bytes == 0 and not isinstance(exc, _CutOff):
                raise BagError(f"{result.source}: not a readable MCAP file ({exc})") from exc
            result.stopped_by = str(exc) or type(exc).__name__
            return
        if isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel) and record.id not in connections and \
                record.id not in unusable:
            schema = schemas.get(record.schema_id)
            if schema is None or record.message_encoding != "cdr":
                unusable[record.id] = record.topic
            else:
                connections[record.id] = _add_topic(bag, typestore, record, schema)
        elif isinstance(record, Message):
            if record.channel_id in connections:
                bag.write(connections[record.channel_id], record.log_time, record.data)
            else:
                topic = unusable.get(record.channel_id, f"channel {record.channel_id}")
                result.unusable[topic] = result.unusable.get(topic, 0) + 1
        elif isinstance(record, DataEnd):  # the summary after it holds no messages
            return
        result.kept_bytes = file.tell()
