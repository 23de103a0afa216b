"""The fuzzed images of test_fuzz_adapters.py sent to live extractor nodes over real DDS.

One raw and one compressed extractor (random weights, CPU) run in this process. Each drawn
message is published on its own; the node must count it as ``processed`` (features with its
stamp arrive) when msg_adapters converts it to an image the extractor takes, else as
``malformed``; then it must answer the next valid image. Nothing else may happen: no
``failed`` frame, no dead worker. Case counts are printed (``pytest -s``).
"""
from __future__ import annotations

import collections
import types

import cv2
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image, PointCloud2  # noqa: E402
from test_fuzz_adapters import compressed_payloads, image_fields  # noqa: E402
from test_nodes import Ros, extractor, image_msg, publish_until, scene, wait_until  # noqa: E402

import msg_adapters as ma  # noqa: E402
from clidd_ros.extractor import MIN_SIDE  # noqa: E402

OUTCOMES: collections.Counter = collections.Counter()
FAST = [Parameter("max_keypoints", value=64), Parameter("qos_reliability", value="reliable"),
        Parameter("qos_depth", value=10)]


class LiveExtractor:
    """An extractor node under ``namespace`` with a publisher and a features collector."""

    def __init__(self, ros: Ros, namespace: str, compressed: bool):
        self.node = extractor(ros, *FAST, Parameter("transport",
                                                    value="compressed" if compressed else "raw"),
                              namespace=namespace)
        self.features = ros.collect(PointCloud2, f"{namespace}/features", 50)
        self.publisher = ros.publisher(CompressedImage if compressed else Image,
                                       f"{namespace}/image" + ("/compressed" if compressed
                                                               else ""), 10)
        ros.wait_for_publisher(f"{namespace}/features")
        self.compressed = compressed
        self.sec = 1000

    def counters(self) -> dict[str, int]:
        return self.node.health.counters.snapshot()

    def valid(self):
        """A 64x64 scene under the next stamp, in this node's transport."""
        self.sec += 1
        image = scene(64, 64, seed=self.sec)
        if not self.compressed:
            return image_msg(image, "mono8", sec=self.sec)
        msg = CompressedImage(format="png", data=cv2.imencode(".png", image)[1].tobytes())
        msg.header.stamp.sec = self.sec
        return msg

    def send(self, msg) -> str:
        """Publish one message; its outcome once the node has counted it."""
        before = self.counters()
        self.sec += 1
        msg.header.stamp.sec = self.sec
        self.publisher.publish(msg)
        handled = ("processed", "malformed", "failed")
        assert wait_until(lambda: sum(self.counters()[k] - before[k] for k in handled) >= 1), \
            f"the node never handled the message: {self.counters()}"
        after = self.counters()
        assert after["dropped"] == before["dropped"], "a fuzz case was dropped, not handled"
        return next(k for k in handled if after[k] > before[k])

    def answers_next_valid_image(self) -> None:
        msg = self.valid()
        count = len(self.features)
        self.publisher.publish(msg)
        assert wait_until(lambda: any(f.header.stamp.sec == msg.header.stamp.sec
                                      for f in self.features[count:])), \
            f"no features for the valid image after a fuzz case: {self.counters()}"


def expected_outcome(msg) -> str:
    """processed if msg_adapters yields an extractor input of at least MIN_SIDE a side."""
    try:
        image = ma.image_msg_to_extractor_input(msg)
    except ma.AdapterError:
        return "malformed"
    return "processed" if min(image.shape[:2]) >= MIN_SIDE else "malformed"


@pytest.fixture
def live(ros_domain_id):
    ros = Ros(ros_domain_id)
    nodes = types.SimpleNamespace(raw=LiveExtractor(ros, "/raw", compressed=False),
                                  compressed=LiveExtractor(ros, "/compressed", compressed=True))
    for node in (nodes.raw, nodes.compressed):  # discovery settled: the first image came back
        publish_until(node.publisher, node.valid(), node.features)
    yield nodes
    ros.close()


def rclpy_image(fields):
    msg = Image(height=fields.height, width=fields.width, step=min(fields.step, 2**32 - 1),
                is_bigendian=fields.is_bigendian)
    msg.encoding = fields.encoding
    msg.data = fields.data
    return msg


SIDES = (MIN_SIDE - 2, MIN_SIDE + 16)
EXTRACTOR_ENCODINGS = ("mono8", "mono16", "rgb8", "bgr8", "bgra16", "bayer_grbg8", "yuv422",
                       "32FC1", "64FC1", "8UC3")
NODE_SETTINGS = settings(max_examples=50, deadline=None, derandomize=True,
                         suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                HealthCheck.too_slow])


@NODE_SETTINGS
@given(image=st.one_of(image_fields(bounded=True, sides=SIDES, encodings=EXTRACTOR_ENCODINGS),
                       image_fields(bounded=True, sides=SIDES)),
       payload=compressed_payloads())
def test_fuzzed_images_counted_and_the_node_answers_the_next_one(live, image, payload):
    msg = rclpy_image(image)
    outcome = live.raw.send(msg)
    assert outcome == expected_outcome(msg), (outcome, image.encoding, image.height, image.width)
    OUTCOMES[f"raw: {outcome}"] += 1
    live.raw.answers_next_valid_image()

    image_format, data, pixels = payload
    if pixels is not None:  # a decodable PNG: enlarge it past the extractor's minimum size
        factor = -(-MIN_SIDE // min(pixels.shape[:2]))
        data = cv2.imencode(".png", pixels.repeat(factor, 0).repeat(factor, 1))[1].tobytes()
    msg = CompressedImage(format=image_format)
    msg.data = data
    outcome = live.compressed.send(msg)
    assert outcome == expected_outcome(msg), (outcome, image_format, len(data))
    OUTCOMES[f"compressed: {outcome}"] += 1
    live.compressed.answers_next_valid_image()


def test_zz_report_case_counts():
    total = sum(OUTCOMES.values())
    print(f"\nfuzz cases through live extractor nodes: {total}")
    for outcome, count in sorted(OUTCOMES.items()):
        print(f"  {count:5d}  {outcome}")
    if total:
        assert OUTCOMES["raw: processed"] and OUTCOMES["raw: malformed"]
        assert OUTCOMES["compressed: processed"] and OUTCOMES["compressed: malformed"]
