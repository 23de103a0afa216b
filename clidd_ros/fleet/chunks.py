"""The output of a chunked input, written in this process from its chunks' results
(:class:`ChunkedOutput`)."""
from __future__ import annotations

from collections.abc import Iterator

from ..bagio import BagError, BagReader, BagWriter
from ..bagio.messages import TYPES
from ..bagtools.process import (
    POINTCLOUD2,
    TopicStats,
    declare_topics,
    features_topic,
    matches_topic,
)
from ..pipeline import FrameMatcher, Incompatible, decode_features
from .resume import FleetSettings, fleet_custom_data, remove_stale_partials
from .tasks import Task, TaskResult


class ChunkedOutput:
    """Writes the output of one chunked input from its chunks' results, as they arrive in any
    order, in chunk order. This process copies the input itself, reading it once from start
    to end, and writes after each image the messages its chunk made for it: a chunk's part
    of the output is its frames and every other message logged before the next chunk's first
    frame (the first chunk's also what comes before frame 0). Each chunk matched its frames
    among themselves; the first features message of a topic in a chunk is matched here
    against that topic's last one before the chunk, and the matches message goes right after
    it, where the unchunked loop writes it."""

    def __init__(self, task: Task, settings: FleetSettings, settings_digest: str):
        self.job, self.chunks = task.job, task.chunks
        self.settings, self.settings_digest = settings, settings_digest
        self.topics: dict[str, TopicStats] = {}
        self.workers: list[str] = []
        self.seconds = 0.0
        self.stale_partials = 0
        self._waiting: dict[int, TaskResult] = {}
        self._next = 0
        self._reader: BagReader | None = None
        self._input: Iterator | None = None  # the input's messages, copied up to here
        self._held = None  # the message read last: the first frame of the next chunk
        self._bag: BagWriter | None = None
        self._image_topics: set[str] = set()  # those processed
        self._copies: dict = {}  # input connection id -> its copy
        self._connections: dict[str, object] = {}  # features / matches topic -> connection
        self._matcher = FrameMatcher(settings.matching, matches_cls=TYPES[POINTCLOUD2])
        self._last_features: dict[str, bytes] = {}  # topic -> its last features message

    def add(self, chunk: int, result: TaskResult) -> bool:
        """Take one chunk's result; True once the output is complete and in place."""
        self._waiting[chunk] = result
        self.workers.append(result.worker)
        self.seconds += result.seconds
        while self._next in self._waiting:
            self._write(self._waiting.pop(self._next))
            self._next += 1
        if self._next < self.chunks:
            return False
        self._bag.commit()
        self._reader.close()
        return True

    def abort(self) -> None:
        if self._bag is not None:
            self._bag.abort()
        if self._reader is not None:
            self._reader.close()

    def _open(self) -> None:
        self.stale_partials = remove_stale_partials(self.job.output)
        self._reader = BagReader(self.job.input)
        topics = self._reader.select_image_topics(self.settings.topics)
        self._bag = BagWriter(self.job.output, overwrite=True, custom_data=fleet_custom_data(
            self.job, self.settings, self.settings_digest))
        self._image_topics = set(topics)
        self._copies, outputs = declare_topics(self._reader, self._bag, topics)
        for topic, (features, matches) in outputs.items():
            self._connections[features_topic(topic)] = features
            self._connections[matches_topic(topic)] = matches
        self._input = self._reader.messages()

    def _write(self, result: TaskResult) -> None:
        """Copy the input up to the next chunk's first frame, with this chunk's messages."""
        if self._bag is None:
            self._open()
        last_chunk = self._next == self.chunks - 1
        frames, new = result.frames, result.recorded.messages
        ends = [position for _, _, position in frames[1:]] + [len(new)]
        matched_across: set[str] = set()
        done = 0  # frames of this chunk copied
        while (item := self._held or next(self._input, None)) is not None:
            self._held = None
            conn, timestamp, raw = item
            if conn.topic in self._image_topics and done == len(frames) and not last_chunk:
                self._held = item
                break
            self._bag.write(self._copies[conn.id], timestamp, raw)
            if conn.topic not in self._image_topics:
                continue
            if done == len(frames) or frames[done][:2] != (conn.topic, timestamp):
                raise BagError(f"{self.job.input}: chunk {self._next} processed other frames "
                               "than this process reads there; process it without "
                               "--chunk-frames")
            for topic, stamp, data in new[frames[done][2]:ends[done]]:
                self._bag.write(self._connections[topic], stamp, data)
                if topic == features_topic(conn.topic):
                    if conn.topic not in matched_across:
                        matched_across.add(conn.topic)
                        self._match_across(conn.topic, data, stamp, result)
                    self._last_features[conn.topic] = data
            done += 1
        if done != len(frames):
            raise BagError(f"{self.job.input}: chunk {self._next} processed {len(frames)} "
                           f"frames, this process read {done} there")
        for topic, stats in result.topics.items():
            self.topics.setdefault(topic, TopicStats()).add(stats)

    def _match_across(self, topic: str, data: bytes, timestamp: int,
                      result: TaskResult) -> None:
        previous = self._last_features.get(topic)
        if previous is None:
            return
        matched = self._matcher.match(self._decode(previous), self._decode(data))
        if isinstance(matched, Incompatible):
            if matched.warn:
                result.warnings.append(f"warning: {topic}: {matched.reason}")
            return
        self._bag.write_message(self._connections[matches_topic(topic)], timestamp,
                                matched.message)
        result.topics[topic].match_counts.append(len(matched.idx0))

    def _decode(self, data: bytes):
        # a writable copy: the descriptors become torch tensors, which want writable memory
        return decode_features(self._bag.typestore.deserialize_cdr(bytearray(data),
                                                                   POINTCLOUD2))
