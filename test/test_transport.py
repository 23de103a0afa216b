"""clidd_ros.nodes.transport.SequenceGaps: messages lost before they reached a node, counted
from DDS sequence numbers, and the throttled warning that says how many and why."""
from __future__ import annotations

import pytest

from clidd_ros import runtime
from clidd_ros.nodes import transport


class Logger:
    def __init__(self):
        self.lines: list[str] = []

    def warning(self, text: str) -> None:
        self.lines.append(text)


class Image:
    def __init__(self, size: int):
        self.data = bytes(size)


@pytest.fixture
def clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(transport.time, "monotonic", lambda: now[0])
    return now


def numbered(number: int) -> dict:
    return {"publication_sequence_number": number}


def test_gaps_are_counted_and_said_at_once_then_at_most_every_period(clock, monkeypatch):
    monkeypatch.delenv("RMW_IMPLEMENTATION", raising=False)
    logger = Logger()
    gaps = transport.SequenceGaps(logger, "/camera/image_raw", period=10.0)
    vga = Image(640 * 480 * 3)
    assert [gaps.lost(numbered(n), vga) for n in (5, 6, 7)] == [0, 0, 0]  # 1-4: before us
    assert logger.lines == []
    assert gaps.lost(numbered(10), vga) == 2
    assert logger.lines == [
        "/camera/image_raw: 2 of 6 messages lost before reaching the node: messages of "
        "900 KiB do not fit the 512 KiB shared-memory segment of a Fast DDS publisher with "
        "default settings, which loses most of them: start the publisher (the camera driver) "
        f"with FASTRTPS_DEFAULT_PROFILES_FILE={runtime.FASTDDS_PROFILE}; if it has that "
        "file, they were overwritten before they were taken (a busy CPU: the nodes' qos_depth)"]
    clock[0] += 4.0
    assert gaps.lost(numbered(20), vga) == 9  # within the period: counted, not said
    clock[0] += 2.0
    assert gaps.lost(numbered(21), vga) == 0
    clock[0] += 5.0
    assert gaps.lost(numbered(23), vga) == 1
    assert len(logger.lines) == 2
    assert logger.lines[1].startswith(
        "/camera/image_raw: 10 of 13 messages in the last 7 s lost before reaching the node: "
        "messages of 900 KiB"), logger.lines[1]


def test_small_messages_get_the_other_reason_and_restarts_are_no_loss(clock):
    logger = Logger()
    gaps = transport.SequenceGaps(logger, "features")
    small = Image(1000)
    assert [gaps.lost(numbered(n), small) for n in (1, 2, 1, 2, 4)] == [0, 0, 0, 0, 1]
    assert logger.lines == ["features: 1 of 6 messages lost before reaching the node: DDS "
                            "overwrote them before they were taken (a subscription keeps as "
                            "many as its QoS depth, the nodes' qos_depth): a busy CPU or a "
                            "lossy network"]


def test_serialized_messages_are_sized_and_the_reader_named(clock):
    logger = Logger()
    gaps = transport.SequenceGaps(logger, "/camera/image_raw", reader="the recorder")
    raw = bytes(640 * 480 * 3 + 60)  # a recorder takes the CDR bytes
    assert [gaps.lost(numbered(n), raw) for n in (1, 3)] == [0, 1]
    assert logger.lines[0].startswith("/camera/image_raw: 1 of 3 messages lost before reaching "
                                      "the recorder: messages of 900 KiB do not fit"), logger.lines


def test_without_a_logger_or_sequence_numbers_nothing_is_said():
    gaps = transport.SequenceGaps()
    assert [gaps.lost(numbered(n)) for n in (1, 5)] == [0, 3]
    assert transport.SequenceGaps(Logger()).lost(None) == 0


def test_nothing_is_counted_while_a_topic_has_two_publishers(clock):
    logger = Logger()
    publishers = [1]
    gaps = transport.SequenceGaps(logger, "/image", count_publishers=lambda topic: publishers[0])
    assert [gaps.lost(numbered(n)) for n in (1, 2, 5)] == [0, 0, 2]
    publishers[0] = 2  # a second camera at its message 1, the first at 6, 7
    assert [gaps.lost(numbered(n)) for n in (1, 6, 2, 7)] == [0, 0, 0, 0]
    publishers[0] = 1  # the second is gone: counting starts afresh
    assert [gaps.lost(numbered(n)) for n in (8, 10)] == [0, 1]
    assert logger.lines[1:] == ["/image: 2 publishers: messages lost before reaching the node "
                                "are not counted while there is more than one (each numbers "
                                "its own)"]
