"""Reading bags in tests straight through rosbags (not through clidd_ros.bagio)."""
from __future__ import annotations

from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / "bags"
FIXTURE_BAGS = ("planar_flight", "textured_room")
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def read_topic(bag: Path, topic: str) -> list[tuple[int, object]]:
    """[(log time ns, deserialized message)] of one topic, in time order."""
    with AnyReader([Path(bag)], default_typestore=TYPESTORE) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        assert connections, f"{bag} has no topic {topic}"
        return [(t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages(connections)]


def topic_counts(bag: Path) -> dict[str, int]:
    with AnyReader([Path(bag)], default_typestore=TYPESTORE) as reader:
        counts: dict[str, int] = {}
        for conn, _, _ in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
        return counts


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
