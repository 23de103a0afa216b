"""`clidd-bag process`: a bag in, the same bag plus features and matches topics out.

Per image topic T the output gains ``T/features`` (one PointCloud2 per image, the image's
header) and ``T/matches`` (each frame against the previous one of T, header of the newer
frame). The work per frame is :mod:`clidd_ros.pipeline`'s, the same objects the extractor and
matcher nodes run, so offline and live results agree. With ``vo=True`` it also gains ``T/odom``
(nav_msgs/Odometry from :class:`clidd_ros.vo.MatchesOdometry`, the vo node's own code, with the
CameraInfo beside T). Every input message is copied unchanged, at its original log time; the
new messages take the log time of their image.

:class:`BagProcessor` is the bag loop itself: over a whole bag here, or over one
:class:`FrameRange` of its images on a fleet worker (:mod:`clidd_ros.fleet`), which
seeks to the range and keeps only the new messages (:class:`RecordedBag`) for the process that
copies the input and writes the output.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from ..bagio import BagReader, BagWriter
from ..bagio.messages import TYPES
from ..bagio.reader import jazzy_typestore
from ..pipeline import (
    ExtractorSettings,
    FeaturePipeline,
    FrameMatcher,
    Incompatible,
    MalformedInput,
    MatchSettings,
    SequentialPairs,
    decode_features,
)
from ..vo import MatchesOdometry, VOSettings, odometry_message
from .record import camera_info_topic

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"


def features_topic(image_topic: str) -> str:
    return f"{image_topic.rstrip('/')}/features"


def matches_topic(image_topic: str) -> str:
    return f"{image_topic.rstrip('/')}/matches"


def odom_topic(image_topic: str) -> str:
    return f"{image_topic.rstrip('/')}/odom"


@dataclass
class TopicOdometry:
    """The offline vo node of one image topic: its tracker, calibration topic and output."""

    tracker: MatchesOdometry
    camera_info_topic: str
    connection: object
    camera_info: object = None


@dataclass
class TopicStats:
    """What one image topic gave: one entry per features / matches message, so that sums,
    means and medians all come from the same record."""

    keypoint_counts: list[int] = field(default_factory=list)  # per features message
    match_counts: list[int] = field(default_factory=list)  # per matches message
    skipped: int = 0
    odometry: int = 0
    odometry_failures: int = 0

    @property
    def frames(self) -> int:
        return len(self.keypoint_counts)

    @property
    def match_messages(self) -> int:
        return len(self.match_counts)

    def add(self, other: TopicStats) -> None:
        """Fold in the stats of a later frame range of the same topic."""
        self.keypoint_counts += other.keypoint_counts
        self.match_counts += other.match_counts
        self.skipped += other.skipped
        self.odometry += other.odometry
        self.odometry_failures += other.odometry_failures


@dataclass
class ProcessSummary:
    output: Path
    topics: dict[str, TopicStats] = field(default_factory=dict)
    seconds: float = 0.0
    interrupted: bool = False

    @property
    def skipped(self) -> int:
        return sum(s.skipped for s in self.topics.values())

    def lines(self) -> list[str]:
        frames = sum(s.frames for s in self.topics.values())
        rate = frames / self.seconds if self.seconds > 0 else 0.0
        state = "interrupted, kept what was processed" if self.interrupted else "complete"
        lines = [f"wrote {self.output} ({state}): {frames} frames in {self.seconds:.1f} s "
                 f"({rate:.1f} frames/s)"]
        for topic, s in self.topics.items():
            mean_kp = sum(s.keypoint_counts) / s.frames if s.frames else 0.0
            mean_m = sum(s.match_counts) / s.match_messages if s.match_messages else 0.0
            lines.append(f"  {topic}: {s.frames} features messages (mean {mean_kp:.0f} "
                         f"keypoints), {s.match_messages} matches messages (mean {mean_m:.0f} "
                         f"matches), {s.skipped} frames skipped")
            if s.odometry or s.odometry_failures:
                lines.append(f"  {topic}: {s.odometry} odometry messages, "
                             f"{s.odometry_failures} VO failures (pose kept)")
        return lines


@dataclass(frozen=True)
class FrameRange:
    """Image frames ``start`` up to ``stop`` (None: the end) of a bag, counted over the
    processed image topics together, in message order. ``start_ns`` is the log time of frame
    ``start`` and ``skip`` how many frames before it share that log time: a reader seeks
    there rather than reading the bag from its beginning."""

    start: int = 0
    stop: int | None = None
    start_ns: int | None = None
    skip: int = 0


@dataclass
class RangeOutput:
    """What :meth:`BagProcessor.run` or :meth:`~BagProcessor.run_range` did: per image topic
    its stats; for a range also every frame's (topic, log time, position of its first new
    message in ``recorded``), its frames with no new message (skipped ones) included."""

    topics: dict[str, TopicStats]
    frames: list[tuple[str, int, int]] = field(default_factory=list)
    recorded: RecordedBag | None = None
    interrupted: bool = False


@dataclass(frozen=True)
class RecordedTopic:
    topic: str
    msgtype: str


class RecordedBag:
    """Stands in for a :class:`BagWriter`: keeps the messages written, (topic, log time,
    CDR) in their order, for another process to write into the real bag."""

    def __init__(self):
        self.messages: list[tuple[str, int, bytes]] = []
        self._typestore = None

    def add_topic(self, topic: str, msgtype: str) -> RecordedTopic:
        return RecordedTopic(topic, msgtype)

    def write(self, connection: RecordedTopic, timestamp_ns: int, data) -> None:
        self.messages.append((connection.topic, int(timestamp_ns), bytes(data)))

    def write_message(self, connection: RecordedTopic, timestamp_ns: int, message) -> None:
        if self._typestore is None:
            self._typestore = jazzy_typestore()
        self.write(connection, timestamp_ns,
                   self._typestore.serialize_cdr(message, connection.msgtype))

    def __getstate__(self):  # the typestore is rebuilt where needed, not shipped between hosts
        return {**self.__dict__, "_typestore": None}


def declare_topics(reader: BagReader, bag, image_topics: list[str]) -> tuple[dict, dict]:
    """Every topic of ``reader`` on ``bag``, then features and matches per image topic:
    ({input connection id: its copy}, {image topic: (features, matches) connections})."""
    copies = {}
    for conn in reader.connections:
        msgdef, digest = reader.definition(conn)
        copies[conn.id] = bag.add_topic(conn.topic, conn.msgtype, msgdef=msgdef,
                                        rihs01=digest, qos=conn.ext.offered_qos_profiles)
    return copies, _declare_outputs(bag, image_topics)


def _declare_outputs(bag, image_topics: list[str]) -> dict:
    return {t: (bag.add_topic(features_topic(t), POINTCLOUD2),
                bag.add_topic(matches_topic(t), POINTCLOUD2)) for t in image_topics}


class BagProcessor:
    """The per-frame objects of one process (the Extractor is loaded once, here) and the bag
    loop that runs them over a frame range of an open bag into a writer.

    ValueError / WeightsError / RuntimeError for bad settings, from the constructor.
    """

    def __init__(self, extractor: ExtractorSettings, matching: MatchSettings,
                 descriptor_encoding: str = "float32", vo: VOSettings | None = None):
        self.pipeline = FeaturePipeline(extractor, descriptor_encoding,
                                        features_cls=TYPES[POINTCLOUD2])
        self.matching = matching
        FrameMatcher(matching)  # refuses bad settings now, before any bag is touched
        self.vo = vo

    def run(self, reader: BagReader, bag: BagWriter, image_topics: list[str],
            on_frame: Callable[[], None] = lambda: None,
            stop: Callable[[], bool] = lambda: False,
            warn: Callable[[str], None] = print) -> RangeOutput:
        """Copy every message of the bag into ``bag`` and add features, matches (and
        odometry) for its frames. ``stop()`` is polled between messages."""
        copies, outputs = declare_topics(reader, bag, image_topics)
        odometry = {} if self.vo is None else {
            t: TopicOdometry(MatchesOdometry(self.vo), camera_info_topic(t),
                             bag.add_topic(odom_topic(t), ODOMETRY))
            for t in image_topics}
        calibrations = {o.camera_info_topic: o for o in odometry.values()}
        result = RangeOutput({t: TopicStats() for t in image_topics})
        sink = _CountingSink(bag)
        frame = self._frame_context(sink, warn)
        for conn, timestamp, raw in reader.messages():
            if stop():
                result.interrupted = True
                break
            sink.write(copies[conn.id], timestamp, raw)
            if conn.topic in calibrations:
                calibrations[conn.topic].camera_info = reader.deserialize(raw, conn.msgtype)
            if conn.topic not in outputs:
                continue
            matched = frame.process(reader.deserialize(raw, conn.msgtype), conn.topic,
                                    timestamp, outputs[conn.topic], result)
            if matched is not None and conn.topic in odometry:
                _write_odometry(matched, odometry[conn.topic], sink, timestamp,
                                result.topics[conn.topic])
            on_frame()
        return result

    def run_range(self, reader: BagReader, image_topics: list[str], frames: FrameRange,
                  on_frame: Callable[[], None] = lambda: None,
                  stop: Callable[[], bool] = lambda: False,
                  warn: Callable[[str], None] = print) -> RangeOutput:
        """Features and matches of the image frames in ``frames`` only, read from the range's
        start time on, into ``RangeOutput.recorded``; no input message is copied (whoever
        joins the ranges copies the input). Frames are matched within the range: the first
        frame of a topic in a later range is matched by whoever joins them. ``stop()`` is
        polled between frames."""
        recorded = RecordedBag()
        outputs = _declare_outputs(recorded, image_topics)
        result = RangeOutput({t: TopicStats() for t in image_topics}, recorded=recorded)
        sink = _CountingSink(recorded)
        frame = self._frame_context(sink, warn)
        wanted = None if frames.stop is None else frames.stop - frames.start
        skip = frames.skip
        for conn, timestamp, raw in reader.messages(reader.connections_for(image_topics),
                                                    start=frames.start_ns):
            if skip:  # frames of the range before, logged at this range's start time
                skip -= 1
                continue
            if stop():
                result.interrupted = True
                break
            result.frames.append((conn.topic, timestamp, sink.written))
            frame.process(reader.deserialize(raw, conn.msgtype), conn.topic, timestamp,
                          outputs[conn.topic], result)
            on_frame()
            if len(result.frames) == wanted:
                break
        return result

    def _frame_context(self, sink: _CountingSink, warn: Callable[[str], None]) -> _FrameContext:
        """The per-frame objects of one run: matches only within it."""
        return _FrameContext(self.pipeline,
                             FrameMatcher(self.matching, matches_cls=TYPES[POINTCLOUD2]),
                             SequentialPairs(), sink, warn)


def process_bag(input_path: str | Path, output_path: str | Path, topics: list[str] | None,
                extractor: ExtractorSettings, matching: MatchSettings,
                descriptor_encoding: str = "float32", overwrite: bool = False,
                progress: bool = True, stop: Callable[[], bool] = lambda: False,
                vo: VOSettings | None = None) -> ProcessSummary:
    """Process ``input_path`` into ``output_path`` (see the module docstring).

    BagError for a bad input or output; ValueError / WeightsError / RuntimeError for bad
    settings, before the output is created. ``stop()`` is polled between messages: when it
    turns true the output is closed with what was processed so far. ``vo`` adds ``T/odom``.
    """
    with BagReader(input_path) as reader:
        image_topics = reader.select_image_topics(topics)
        processor = BagProcessor(extractor, matching, descriptor_encoding, vo)
        total = sum(reader.topics()[t].count for t in image_topics)
        start = time.perf_counter()
        with BagWriter(output_path, overwrite=overwrite,
                       custom_data=output_custom_data(input_path, extractor)) as bag, \
                tqdm(total=total, unit="frame", disable=not progress, file=sys.stderr,
                     desc="process") as bar:
            done = processor.run(reader, bag, image_topics, on_frame=bar.update, stop=stop,
                                 warn=lambda text: bar.write(text, file=sys.stderr))
        return ProcessSummary(Path(output_path), done.topics, time.perf_counter() - start,
                              done.interrupted)


def output_custom_data(input_path: str | Path, extractor: ExtractorSettings) -> dict[str, str]:
    """The metadata.yaml custom_data of an output bag: where it came from, with what."""
    return {"processed_from": str(Path(input_path).resolve().name),
            "clidd_variant": extractor.variant,
            "clidd_weights": extractor.weights or "shipped"}


class _CountingSink:
    """The output bag, counting the messages written (RangeOutput.frames positions)."""

    def __init__(self, bag):
        self.bag = bag
        self.written = 0

    def write(self, connection, timestamp, data) -> None:
        self.bag.write(connection, timestamp, data)
        self.written += 1

    def write_message(self, connection, timestamp, message) -> None:
        self.bag.write_message(connection, timestamp, message)
        self.written += 1


def _write_odometry(matches_msg, odometry: TopicOdometry, sink, timestamp, stats) -> None:
    record = odometry.tracker.process(matches_msg, odometry.camera_info)
    if not record.step.ok:
        stats.odometry_failures += 1
        return
    sink.write_message(odometry.connection, timestamp,
                       odometry_message(record, TYPES[ODOMETRY], "odom", record.frame_id))
    stats.odometry += 1


@dataclass
class _FrameContext:
    pipeline: FeaturePipeline
    matcher: FrameMatcher
    pairs: SequentialPairs
    sink: _CountingSink
    warn: Callable[[str], None]

    def process(self, msg, topic, timestamp, outputs, result: RangeOutput):
        """Features (and matches against the previous frame) of one image; returns the
        matches message written, or None."""
        features_conn, matches_conn = outputs
        stats = result.topics[topic]
        try:
            frame = self.pipeline.process(msg)
        except (MalformedInput, RuntimeError) as exc:
            stats.skipped += 1
            self.warn(f"warning: {topic}: skipped the frame at {timestamp} ns: {exc}")
            return None
        self.sink.write_message(features_conn, timestamp, frame.message)
        stats.keypoint_counts.append(len(frame.features))
        pair = self.pairs.push(decode_features(frame.message), source=topic)
        if pair is None:
            return None
        matched = self.matcher.match(*pair)
        if isinstance(matched, Incompatible):
            if matched.warn:
                self.warn(f"warning: {topic}: {matched.reason}")
            return None
        self.sink.write_message(matches_conn, timestamp, matched.message)
        stats.match_counts.append(len(matched.idx0))
        return matched.message
