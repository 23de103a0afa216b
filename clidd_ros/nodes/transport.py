"""How the nodes meet the wire: subscription QoS, logging when a publisher or subscription
matches its other end, and messages lost between publisher and subscription."""
from __future__ import annotations

import time

from ..runtime import lost_messages_hint


def qos_profile(depth: int, reliability: str):
    """Sensor-data style QoS (keep last ``depth``, volatile) with the chosen reliability."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, durability=DurabilityPolicy.VOLATILE,
        reliability=(ReliabilityPolicy.RELIABLE if reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT))


def logged_matches(node, topic: str, publisher: bool):
    """Event callbacks that log each change in how many peers ``topic`` is matched with, and
    warn about a peer whose QoS cannot match, saying which setting to change.

    DDS matches the two ends of a topic separately: a recorder whose reader already has our
    writer may not be known to the writer yet, and what we publish meanwhile never reaches it.
    These lines, not the graph, say when a peer is connected in both directions.
    """
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
    from rclpy.qos import QoSPolicyKind, qos_policy_name_from_kind

    name = node.resolve_topic_name(topic)
    peer = "subscriber" if publisher else "publisher"

    def matched(status) -> None:
        if not status.current_count_change:
            return  # DDS also reports changes of the all-time total alone
        count = status.current_count
        node.get_logger().info(f"{name}: matched with {count} {peer}{'' if count == 1 else 's'}")

    def incompatible(status) -> None:
        policy = qos_policy_name_from_kind(status.last_policy_kind)
        if publisher:
            line = (f"{name}: a subscriber asks for QoS this node does not offer ({policy}): it "
                    "gets nothing from it")
        else:
            line = (f"{name}: a publisher offers QoS this node cannot take ({policy}): nothing "
                    "arrives from it")
            if status.last_policy_kind == QoSPolicyKind.RELIABILITY:
                line += ("; it publishes best effort (as camera drivers do) and this node asks "
                         "for reliable: set qos_reliability:=best_effort")
        node.get_logger().warning(line)

    return (PublisherEventCallbacks if publisher else SubscriptionEventCallbacks)(
        matched=matched, incompatible_qos=incompatible)


def type_name(msg_type) -> str:
    """A message class's ROS name, as the graph reports it: ``sensor_msgs/msg/Image``."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


TRANSPORT_HINTS = {  # (this node's type, the publisher's): what to change
    ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"):
        "for compressed images set transport:=compressed, and remap image/compressed",
    ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"):
        "for raw images set transport:=raw, and remap image",
}


class TopicTypeCheck:
    """Warns, once per topic and set of types, when a subscription has no publisher but the
    graph has publishers of its topic with another message type: DDS never connects the two
    and nothing else says so (a CompressedImage topic remapped onto ``image``)."""

    def __init__(self, node):
        self._node = node
        self._said: set[tuple[str, frozenset]] = set()

    def check(self) -> list[str]:
        """The lines warned by this call (a timer's callback)."""
        lines = []
        for subscription in self._node.subscriptions:
            if subscription.get_publisher_count():
                continue
            topic, ours = subscription.topic_name, type_name(subscription.msg_type)
            theirs = frozenset(info.topic_type for info in
                               self._node.get_publishers_info_by_topic(topic)) - {ours}
            if not theirs or (topic, theirs) in self._said:
                continue
            self._said.add((topic, theirs))
            hint = next((TRANSPORT_HINTS[ours, other] for other in sorted(theirs)
                         if (ours, other) in TRANSPORT_HINTS), f"remap it to a topic of {ours}")
            line = (f"{topic}: published as {', '.join(sorted(theirs))}, but this node takes "
                    f"{ours}: DDS never connects the two, nothing arrives; {hint}")
            self._node.get_logger().warning(line)
            lines.append(line)
        return lines


class SequenceGaps:
    """Messages lost before they reached the node, from DDS publication sequence numbers,
    and (given a logger) a WARN line about them at most every ``period`` seconds: how many of
    how many since the last line, and the likely reason
    (:func:`clidd_ros.runtime.lost_messages_hint`). The counts go to the node's counters.

    Each publisher numbers its own messages: with one (the usual camera driver) a jump
    forward counts the skipped numbers and a jump back (a restarted driver) restarts the
    count. Given ``count_publishers`` (a node's, asked with the topic at each message: a few
    microseconds), nothing is counted while the topic has more than one publisher, whose
    numbers interleave (a camera at message 1000 and one that just started would make 999
    lost of every other message), and the node says so once.
    """

    def __init__(self, logger=None, topic: str = "", period: float = 10.0,
                 reader: str = "the node", count_publishers=None):
        self._count_publishers = count_publishers
        self._shared_said = False
        self._last: int | None = None
        self.total = 0  # lost since this subscription began
        self._logger, self._topic, self._period, self._reader = logger, topic, period, reader
        self._lost = self._received = 0
        self._since: float | None = None  # the first message since the last line
        self._warned = -float("inf")  # the first loss is said at once

    def lost(self, message_info, msg=None) -> int:
        """How many were lost before this message (``msg``, a message or its serialized
        bytes: for the warning's sizes)."""
        number = (message_info or {}).get("publication_sequence_number")
        if not number:
            return 0
        publishers = self._count_publishers(self._topic) if self._count_publishers else 1
        if publishers > 1:
            self._last = None  # counting starts afresh once one publisher is left
            if not self._shared_said and self._logger is not None:
                self._shared_said = True
                self._logger.warning(
                    f"{self._topic}: {publishers} publishers: messages lost before reaching "
                    f"{self._reader} are not counted while there is more than one (each "
                    "numbers its own)")
            return 0
        gap = number - self._last - 1 if self._last is not None and number > self._last else 0
        self._last = number
        self.total += gap
        if self._logger is not None:
            self._warn(gap, msg)
        return gap

    def _warn(self, gap: int, msg) -> None:
        now = time.monotonic()
        if self._since is None:
            self._since = now
        self._lost += gap
        self._received += 1
        if not self._lost or now - self._warned < self._period:
            return
        seconds = now - self._since
        self._logger.warning(
            f"{self._topic}: {self._lost} of {self._lost + self._received} messages "
            f"{f'in the last {seconds:.0f} s ' if seconds >= 1 else ''}lost before reaching "
            f"{self._reader}: {lost_messages_hint(_size(msg))}")
        self._lost = self._received = 0
        self._since, self._warned = None, now


def _size(msg) -> int:
    """Bytes of a serialized message, or of a message's ``data`` (an image's pixels)."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        return len(msg)
    return len(getattr(msg, "data", b""))
