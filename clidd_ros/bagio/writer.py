"""Writing rosbag2 MCAP bags with rosbags, never leaving a half-written bag behind.

The bag is written under a hidden temporary folder next to the target and renamed into place
by :meth:`BagWriter.commit`; :meth:`BagWriter.abort` deletes it. Used as a context manager, a
normal exit or KeyboardInterrupt commits (the bag holds everything written so far and is
properly closed), any other exception aborts. Message definitions go into the MCAP schemas,
so Foxglove and the mcap tools can decode every topic.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

from rosbags.interfaces import Connection, Qos
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from .errors import BagError
from .reader import jazzy_typestore


class BagWriter:
    """A rosbag2 folder (metadata.yaml + one .mcap) written atomically at ``path``."""

    def __init__(self, path: str | Path, *, overwrite: bool = False, compress: bool = True,
                 custom_data: dict[str, str] | None = None):
        self.path = Path(path)
        self.overwrite = overwrite
        self.typestore = jazzy_typestore()
        self.counts: dict[str, int] = {}
        if self.path.exists() and not overwrite:
            raise BagError(f"{self.path} exists already; choose another output or pass "
                           "--overwrite")
        if not self.path.parent.is_dir():
            raise BagError(f"{self.path}: the folder {self.path.parent} does not exist")
        try:
            self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-",
                                                 dir=self.path.parent))
        except OSError as exc:
            raise BagError(f"{self.path}: cannot create a temporary folder next to it "
                           f"({exc})") from exc
        self._writer = Writer(self._tmpdir / self.path.name, version=Writer.VERSION_LATEST,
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
        os.replace(self._tmpdir / self.path.name, self.path)
        self._tmpdir.rmdir()
        return self.path

    def abort(self) -> None:
        """Drop everything written; nothing is left at ``path`` or in the temporary folder."""
        if self._open:
            self._open = False
            self._writer.abort()
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            if self._open:
                self.commit()
        else:
            self.abort()
