"""Writing rosbag2 MCAP bags with rosbags, never leaving a half-written bag behind.

The bag is written under a hidden temporary folder next to the target (``partial``,
``.<name>.partial-*``) and renamed into place by :meth:`BagWriter.commit`; :meth:`BagWriter.abort`
deletes it. Used as a context manager, a normal exit or KeyboardInterrupt commits (the bag holds
everything written so far and is properly closed), any other exception aborts. Missing parent
folders of the target are created, as ``ros2 bag record -o`` does. Message definitions go into
the MCAP schemas, so Foxglove and the mcap tools can decode every topic.

A process that dies without either (SIGKILL, the OOM killer, power loss) leaves the partial
folder: an MCAP without summary or metadata.yaml, which :func:`clidd_ros.bagio.recover` turns
into a bag. rosbags keeps the open chunk in memory until it reaches 1 MiB, so a slow topic
would lose minutes; with ``chunk_seconds`` no message stays in memory longer than that.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from rosbags.interfaces import Connection, Qos
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from .errors import BagError
from .reader import jazzy_typestore


class BagWriter:
    """A rosbag2 folder (metadata.yaml + one .mcap) written atomically at ``path``."""

    def __init__(self, path: str | Path, *, overwrite: bool = False, compress: bool = True,
                 custom_data: dict[str, str] | None = None, chunk_seconds: float | None = None):
        self.path = Path(path)
        self.overwrite = overwrite
        self.typestore = jazzy_typestore()
        self.counts: dict[str, int] = {}
        if chunk_seconds is not None and not chunk_seconds >= 0:
            raise BagError(f"{self.path}: chunk_seconds must be >= 0, got {chunk_seconds}")
        self._chunk_seconds = chunk_seconds
        self._chunk_opened: float | None = None  # monotonic time of the oldest unsaved message
        if self.path.exists() and not overwrite:
            raise BagError(f"{self.path} exists already; choose another output or pass "
                           "--overwrite")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # where the bag is written until commit
            self.partial = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-",
                                                 dir=self.path.parent))
        except OSError as exc:
            raise BagError(f"{self.path}: cannot create its folder or a temporary folder "
                           f"next to it ({exc})") from exc
        self._writer = Writer(self.partial / self.path.name, version=Writer.VERSION_LATEST,
                              storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, value)
        self._writer.open()
        self._open = True

    def add_topic(self, topic: str, msgtype: str, *, msgdef: str | None = None,
                  rihs01: str | None = None, qos: Sequence[Qos] = ()) -> Connection:
        """A connection for ``topic``; the definition defaults to the Jazzy typestore's."""
        if msgdef is None or rihs01 is None:
            if msgtype not in self.typestore.types:
                raise BagError(f"{self.path}: no definition for message type {msgtype}")
            msgdef = self.typestore.generate_msgdef(msgtype, ros_version=2)[0]
            rihs01 = self.typestore.hash_rihs01(msgtype)
        self.counts.setdefault(topic, 0)
        return self._writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=rihs01,
                                           offered_qos_profiles=list(qos))

    def write(self, connection: Connection, timestamp_ns: int, data: bytes | memoryview) -> None:
        self._writer.write(connection, int(timestamp_ns), data)
        self.counts[connection.topic] += 1
        if self._chunk_seconds is not None:
            if self._chunk_opened is None:
                self._chunk_opened = time.monotonic()
            self.save_due()

    def save_due(self) -> None:
        """With ``chunk_seconds``: once the oldest unsaved message is that old, close the
        MCAP chunk and hand the file to the disk (flush and fsync), so that a killed process
        loses at most the last ``chunk_seconds`` of messages. Callers also call it while no
        message arrives, or a quiet topic's last messages would wait for the next one."""
        if self._chunk_opened is None or \
                time.monotonic() - self._chunk_opened < self._chunk_seconds:
            return
        # rosbags 0.11's McapWriter: the pending chunk (closed by rosbags itself at 1 MiB,
        # then empty) and the output file.
        storage = self._writer.storage
        if storage.chunk.msgs:
            storage.close_chunk()
        storage.bio.flush()
        os.fsync(storage.bio.fileno())
        self._chunk_opened = None

    def write_message(self, connection: Connection, timestamp_ns: int, message) -> None:
        """Serialize a Jazzy typestore message (CDR, little endian) and write it."""
        self.write(connection, timestamp_ns,
                   self.typestore.serialize_cdr(message, connection.msgtype))

    def commit(self) -> Path:
        """Close the bag and move it to ``path`` (replacing it when ``overwrite``)."""
        if not self._open:
            raise BagError(f"{self.path}: the bag writer is closed already")
        self._open = False
        self._writer.close()
        if self.path.exists():  # only reachable with overwrite=True
            if self.path.is_dir():
                shutil.rmtree(self.path)
            else:
                self.path.unlink()
        os.replace(self.partial / self.path.name, self.path)
        self.partial.rmdir()
        return self.path

    def abort(self) -> None:
        """Drop everything written; nothing is left at ``path`` or in the temporary folder."""
        if self._open:
            self._open = False
            self._writer.abort()
        shutil.rmtree(self.partial, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            if self._open:
                self.commit()
        else:
            self.abort()
