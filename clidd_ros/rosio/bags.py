"""The DDS side of `clidd-bag`: ``play`` (bag -> topics) and ``record --topics`` (topics ->
bag). The bag tools' rclpy side; the rest of them (:mod:`clidd_ros.bagtools`) never imports it.

Messages travel serialized both ways (rclpy publishes and receives raw CDR), so nothing is
deserialized: a bag message is published byte for byte and a received one written as is.
Images (Image, CompressedImage, CameraInfo) are published with sensor-data QoS (best effort,
keep last 5); other topics reliable, keep last 10. The recorder subscribes best effort to
those types and to any topic with a best-effort publisher, else reliable.
"""
from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable
from pathlib import Path

from ..bagio import BagError, BagReader, BagWriter
from ..bagtools.record import SAVE_SECONDS, announce_partial
from ..nodes.transport import SequenceGaps

SENSOR_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage",
                "sensor_msgs/msg/CameraInfo")


def message_class(msgtype: str):
    """rclpy class of a 'pkg/msg/Name' type; BagError when its package is not installed."""
    package, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError) as exc:
        raise BagError(f"no Python message class for {msgtype} (is the {package} package of "
                       "ROS 2 installed?)") from exc


def _init_rclpy():
    from ..runtime import rmw_problem

    problem = rmw_problem()  # rcl would end the process at `import rclpy`
    if problem:
        raise BagError(problem)
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    return rclpy


def _qos(best_effort: bool, depth: int):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      durability=DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.BEST_EFFORT if best_effort
                      else ReliabilityPolicy.RELIABLE)


def parse_remaps(remaps: list[str]) -> dict[str, str]:
    mapping = {}
    for item in remaps:
        source, sep, target = item.partition(":=")
        if not sep or not source or not target:
            raise BagError(f"--remap {item!r}: expected FROM:=TO")
        mapping[source] = target
    return mapping


def play(bag_path: str | Path, rate: float = 1.0, loop: bool = False,
         topics: list[str] | None = None, remaps: list[str] = (),
         wait_for_subscribers: float = 0.0, start_delay: float = 0.5,
         subscribers: int = 1,
         stop: Callable[[], bool] = lambda: False,
         log: Callable[[str], None] = print) -> dict[str, int]:
    """Publish a bag's messages with their recorded spacing divided by ``rate``.

    ``wait_for_subscribers`` > 0: first wait up to that many seconds until each image topic's
    writer is matched with ``subscribers`` readers and with every reader the graph shows on
    the topic. Returns messages published per (output) topic.
    """
    if not rate > 0:
        raise BagError(f"--rate must be positive, got {rate}")
    if subscribers < 1:
        raise BagError(f"--subscribers must be at least 1, got {subscribers}")
    mapping = parse_remaps(list(remaps))
    with BagReader(bag_path) as reader:
        known = reader.topics()
        for name in topics or ():
            if name not in known:
                raise BagError(f"{bag_path}: no topic {name!r} in the bag "
                               f"(topics: {', '.join(sorted(known))})")
        connections = [c for c in reader.connections if not topics or c.topic in topics]
        classes = {c.msgtype: message_class(c.msgtype) for c in connections}
        rclpy = _init_rclpy()
        try:
            node = rclpy.create_node("clidd_bag_play")
            publishers = {}
            for conn in connections:
                out = mapping.get(conn.topic, conn.topic)
                sensor = conn.msgtype in SENSOR_TYPES
                publishers[conn.id] = node.create_publisher(
                    classes[conn.msgtype], out, _qos(sensor, 5 if sensor else 10))
            image_pubs = [publishers[c.id] for c in connections
                          if c.msgtype in SENSOR_TYPES[:2]]
            if wait_for_subscribers > 0:
                _wait_for_readers(node, image_pubs, subscribers, wait_for_subscribers, stop, log)
            time.sleep(start_delay)
            counts = {p.topic_name: 0 for p in publishers.values()}
            while not stop():
                _play_once(reader, connections, publishers, rate, counts, stop)
                if not loop:
                    break
            if not stop():  # Ctrl-C: exit at once
                _let_last_messages_leave(publishers.values())
            return counts
        finally:
            rclpy.try_shutdown()


def _readers_wanted(node, publisher, subscribers: int) -> int:
    # at least ``subscribers``, and every reader the graph shows on the topic (one already
    # matched does not stand in for another)
    return max(subscribers, node.count_subscribers(publisher.topic_name))


def _wait_for_readers(node, publishers, subscribers: int, timeout: float, stop, log) -> None:
    # A clidd extractor with warmup_size subscribes once it is ready: seconds.
    def missing():
        return [(p, wanted) for p in publishers
                if p.get_subscription_count() < (wanted := _readers_wanted(node, p, subscribers))]

    names = ", ".join(p.topic_name for p in publishers)
    log(f"waiting up to {timeout:g} s for {subscribers} subscriber"
        f"{'s' if subscribers > 1 else ''} on {names}")
    started = time.monotonic()
    while not stop() and time.monotonic() < started + timeout and missing():
        time.sleep(0.05)
    short = [f"{p.topic_name} ({p.get_subscription_count()} of {wanted})"
             for p, wanted in missing()]
    if short:
        log(f"warning: subscribers missing after {timeout:.1f} s on {', '.join(short)}; "
            "playing anyway")
    else:
        log(f"subscribed after {time.monotonic() - started:.1f} s; playing")


def _let_last_messages_leave(publishers, timeout: float = 2.0, linger: float = 0.3) -> None:
    """Before the process ends: reliable writers until their readers acknowledged everything
    (at most ``timeout``), then ``linger`` seconds for best-effort ones. Without it the last
    image of a replay was sometimes never delivered (Fast DDS may still be sending it)."""
    from rclpy.duration import Duration

    for publisher in publishers:
        publisher.wait_for_all_acked(Duration(seconds=timeout))
    time.sleep(linger)


def _play_once(reader, connections, publishers, rate, counts, stop) -> None:
    wall_start = time.monotonic()
    bag_start = None
    for conn, timestamp, raw in reader.messages(connections):
        if bag_start is None:
            bag_start = timestamp
        delay = wall_start + (timestamp - bag_start) * 1e-9 / rate - time.monotonic()
        while delay > 0 and not stop():
            time.sleep(min(delay, 0.05))
            delay = wall_start + (timestamp - bag_start) * 1e-9 / rate - time.monotonic()
        if stop():
            return
        publisher = publishers[conn.id]
        publisher.publish(bytes(raw))
        counts[publisher.topic_name] += 1


def record_topics(output: str | Path, topics: list[str], duration: float | None = None,
                  idle_timeout: float | None = None, discovery_timeout: float = 30.0,
                  overwrite: bool = False, stop: Callable[[], bool] = lambda: False,
                  log: Callable[[str], None] = print) -> dict[str, int]:
    """Record live ``topics`` into an MCAP bag until stopped, ``duration`` seconds after
    subscribing, or ``idle_timeout`` seconds without a message once one has arrived. What
    arrived is on disk within :data:`SAVE_SECONDS`, for `clidd-bag recover` after a kill."""
    rclpy = _init_rclpy()
    from rclpy.qos import ReliabilityPolicy

    try:
        node = rclpy.create_node("clidd_bag_record")
        types = _discover(node, rclpy, topics, discovery_timeout, stop)
        with BagWriter(output, overwrite=overwrite,
                       custom_data={"recorded_live": ",".join(topics)},
                       chunk_seconds=SAVE_SECONDS) as bag:
            announce_partial(bag, log)
            last = [None]
            subscriptions = []
            gaps = {topic: SequenceGaps(_Warnings(log), topic, reader="the recorder",
                                         count_publishers=node.count_publishers)
                    for topic in topics}
            for topic in topics:
                connection = bag.add_topic(topic, types[topic])
                best_effort = types[topic] in SENSOR_TYPES or any(
                    info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                    for info in node.get_publishers_info_by_topic(topic))

                def write(raw: bytes, info, connection=connection, topic=topic) -> None:
                    bag.write(connection, time.time_ns(), raw)
                    gaps[topic].lost(info, raw)
                    last[0] = time.monotonic()

                subscriptions.append(node.create_subscription(
                    message_class(types[topic]), topic, write, _qos(best_effort, 100), raw=True))
            _wait_until_matched(node, rclpy, subscriptions, discovery_timeout, stop)
            log("recording " + ", ".join(f"{t} ({types[t]})" for t in topics))
            sys.stdout.flush()
            started = time.monotonic()
            while not stop():
                rclpy.spin_once(node, timeout_sec=0.05)
                bag.save_due()  # also when no message comes
                now = time.monotonic()
                if duration is not None and now - started >= duration:
                    break
                if idle_timeout is not None and last[0] is not None and \
                        now - last[0] >= idle_timeout:
                    break
            if any(g.total for g in gaps.values()):
                log("lost before reaching the recorder (DDS sequence gaps): "
                    + ", ".join(f"{t} {g.total}" for t, g in gaps.items() if g.total))
            return dict(bag.counts)
    finally:
        rclpy.try_shutdown()


class _Warnings:
    """SequenceGaps' logger for a command line: its warnings as `warning: ...` lines."""

    def __init__(self, log: Callable[[str], None]):
        self._log = log

    def warning(self, text: str) -> None:
        self._log(f"warning: {text}")


def _wait_until_matched(node, rclpy, subscriptions, timeout: float, stop) -> None:
    """Until every subscription is matched with each publisher the graph shows on its topic
    (or ``timeout``). That is our end of each match; the writer makes its own, usually at the
    same moment but under load up to seconds later, and what it publishes before that is not
    sent to us (clidd nodes log "<topic>: matched with N subscribers" when theirs is made)."""
    deadline = time.monotonic() + timeout
    while not stop() and time.monotonic() < deadline and any(
            s.get_publisher_count() < node.count_publishers(s.topic_name) for s in subscriptions):
        rclpy.spin_once(node, timeout_sec=0.05)


def _discover(node, rclpy, topics: list[str], timeout: float, stop) -> dict[str, str]:
    """Wait until every topic has a publisher; its type name ('pkg/msg/Name')."""
    deadline = time.monotonic() + timeout
    while True:
        found = {name: kinds for name, kinds in node.get_topic_names_and_types()}
        types = {t: found[t][0] for t in topics if found.get(t)}
        if len(types) == len(topics) or stop():
            break
        if time.monotonic() > deadline:
            missing = [t for t in topics if t not in types]
            raise BagError(f"no publisher appeared on {', '.join(missing)} within "
                           f"{timeout:.0f} s")
        rclpy.spin_once(node, timeout_sec=0.1)
    if len(types) < len(topics):
        raise BagError("stopped before every topic had a publisher; nothing recorded")
    return types
