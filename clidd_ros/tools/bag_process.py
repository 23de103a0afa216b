"""`clidd-bag process`: a bag in, the same bag plus features and matches topics out.

Per image topic T the output gains ``T/features`` (one PointCloud2 per image, the image's
header) and ``T/matches`` (each frame against the previous one of T, header of the newer
frame). The work per frame is :mod:`clidd_ros.pipeline`'s, the same objects the extractor and
matcher nodes run, so offline and live results agree. With ``vo=True`` it also gains ``T/odom``
(nav_msgs/Odometry from :class:`clidd_ros.vo.MatchesOdometry`, the vo node's own code, with the
CameraInfo beside T). Every input message is copied unchanged, at its original log time; the
new messages take the log time of their image.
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
from .bag_record import camera_info_topic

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
    frames: int = 0
    keypoints: int = 0
    match_messages: int = 0
    matches: int = 0
    skipped: int = 0
    odometry: int = 0
    odometry_failures: int = 0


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
            mean_kp = s.keypoints / s.frames if s.frames else 0.0
            mean_m = s.matches / s.match_messages if s.match_messages else 0.0
            lines.append(f"  {topic}: {s.frames} features messages (mean {mean_kp:.0f} "
                         f"keypoints), {s.match_messages} matches messages (mean {mean_m:.0f} "
                         f"matches), {s.skipped} frames skipped")
            if s.odometry or s.odometry_failures:
                lines.append(f"  {topic}: {s.odometry} odometry messages, "
                             f"{s.odometry_failures} VO failures (pose kept)")
        return lines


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
    features_cls = TYPES[POINTCLOUD2]
    with BagReader(input_path) as reader:
        image_topics = reader.select_image_topics(topics)
        pipeline = FeaturePipeline(extractor, descriptor_encoding, features_cls=features_cls)
        matcher = FrameMatcher(matching, matches_cls=features_cls)
        pairs = SequentialPairs()
        summary = ProcessSummary(Path(output_path), {t: TopicStats() for t in image_topics})
        custom = {"processed_from": str(Path(input_path).resolve().name),
                  "clidd_variant": extractor.variant,
                  "clidd_weights": extractor.weights or "shipped"}
        total = sum(reader.topics()[t].count for t in image_topics)
        start = time.perf_counter()
        with BagWriter(output_path, overwrite=overwrite, custom_data=custom) as bag:
            copies = {}
            for conn in reader.connections:
                msgdef, digest = reader.definition(conn)
                copies[conn.id] = bag.add_topic(conn.topic, conn.msgtype, msgdef=msgdef,
                                                rihs01=digest,
                                                qos=conn.ext.offered_qos_profiles)
            outputs = {t: (bag.add_topic(features_topic(t), POINTCLOUD2),
                           bag.add_topic(matches_topic(t), POINTCLOUD2)) for t in image_topics}
            odometry = {} if vo is None else {
                t: TopicOdometry(MatchesOdometry(vo), camera_info_topic(t),
                                 bag.add_topic(odom_topic(t), ODOMETRY))
                for t in image_topics}
            calibrations = {o.camera_info_topic: o for o in odometry.values()}
            with tqdm(total=total, unit="frame", disable=not progress, file=sys.stderr,
                      desc="process") as bar:
                for conn, timestamp, raw in reader.messages():
                    if stop():
                        summary.interrupted = True
                        break
                    bag.write(copies[conn.id], timestamp, raw)
                    if conn.topic in calibrations:
                        calibrations[conn.topic].camera_info = reader.deserialize(raw,
                                                                                   conn.msgtype)
                    if conn.topic not in outputs:
                        continue
                    matched = _process_frame(reader.deserialize(raw, conn.msgtype), conn.topic,
                                             timestamp, pipeline, matcher, pairs, bag,
                                             outputs[conn.topic], summary.topics[conn.topic],
                                             bar)
                    if matched is not None and conn.topic in odometry:
                        _write_odometry(matched, odometry[conn.topic], bag, timestamp,
                                        summary.topics[conn.topic])
                    bar.update()
        summary.seconds = time.perf_counter() - start
    return summary


def _write_odometry(matches_msg, odometry: TopicOdometry, bag, timestamp, stats) -> None:
    record = odometry.tracker.process(matches_msg, odometry.camera_info)
    if not record.step.ok:
        stats.odometry_failures += 1
        return
    bag.write_message(odometry.connection, timestamp,
                      odometry_message(record, TYPES[ODOMETRY], "odom", record.frame_id))
    stats.odometry += 1


def _process_frame(msg, topic, timestamp, pipeline, matcher, pairs, bag, outputs, stats, bar):
    """Features (and matches against the previous frame) of one image; returns the matches
    message written, or None."""
    features_conn, matches_conn = outputs
    try:
        result = pipeline.process(msg)
    except (MalformedInput, RuntimeError) as exc:
        stats.skipped += 1
        bar.write(f"warning: {topic}: skipped the frame at {timestamp} ns: {exc}",
                  file=sys.stderr)
        return None
    bag.write_message(features_conn, timestamp, result.message)
    stats.frames += 1
    stats.keypoints += len(result.features)
    pair = pairs.push(decode_features(result.message), source=topic)
    if pair is None:
        return None
    matched = matcher.match(*pair)
    if isinstance(matched, Incompatible):
        if matched.warn:
            bar.write(f"warning: {topic}: {matched.reason}", file=sys.stderr)
        return None
    bag.write_message(matches_conn, timestamp, matched.message)
    stats.match_messages += 1
    stats.matches += len(matched.idx0)
    return matched.message
