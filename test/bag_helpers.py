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


def write_room_sequence(folder: Path, frames: int) -> Path:
    """The first ``frames`` images of bags/textured_room as a sequence folder (PNG files and
    intrinsics.yaml, the layout `clidd-eval cycles` and `clidd-eval vo` read)."""
    import cv2
    import numpy as np
    import yaml

    from clidd_ros.evaluation import vo as vo_eval

    room = vo_eval.read_bag(vo_eval.DEFAULT_BAG)
    folder.mkdir(parents=True)
    for index, image in enumerate(room.images[:frames]):
        cv2.imwrite(str(folder / f"{index:03d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    k = np.asarray(room.camera_info.k).reshape(3, 3)
    (folder / "intrinsics.yaml").write_text(yaml.safe_dump(
        {"width": int(room.camera_info.width), "height": int(room.camera_info.height),
         "fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]),
         "cy": float(k[1, 2]), "distortion": [0.0] * 5, "rate_hz": 10.0}))
    return folder
