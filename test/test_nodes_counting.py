"""Every message a node receives is counted once: the exit line of each node process adds up
(received = processed + dropped + malformed + failed, in each node's own counter names), with
a frame still waiting at the stop among the drops."""
from __future__ import annotations

import re
import signal

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import test_nodes_process  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402
from test_nodes import (  # noqa: E402
    Ros,
    features_msg,
    image_msg,
    scene,
    wait_for_diagnostics,
    wait_until,
)
from test_nodes_process import RANDOM_CPU, NodeProcess  # noqa: E402
from test_vo import correspondences, motion, with_nan_every_7th_float  # noqa: E402
from test_vo_node import camera_info, matches  # noqa: E402

spawn = test_nodes_process.spawn  # that file's fixture, shared
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
# Every message published reaches the node's worker (a burst is then dropped there, counted).
RELIABLE_ARGS = [*test_nodes_process.RELIABLE_QOS, "-p", "diagnostics_period:=0.1"]


def exit_counts(node: NodeProcess, prog: str) -> dict[str, int]:
    """The counters of ``prog: stopped; counted name value, ...`` after a clean SIGINT."""
    assert node.stop(signal.SIGINT) == 0, node.output()
    line = re.search(rf"{prog}: stopped; counted (.*)", node.output())
    assert line, node.output()
    return {name: int(value) for name, value in
            (item.rsplit(" ", 1) for item in line.group(1).split(", "))}


def publish_to(ros: Ros, node: NodeProcess, msg_type, topic: str, qos=RELIABLE):
    """A publisher whose reader in ``node`` has matched it (reliable, volatile: what is
    published before that is lost)."""
    publisher = ros.publisher(msg_type, topic, qos)
    assert wait_until(lambda: f"/{topic}: matched with 1 publisher" in node.output()), \
        node.output()
    return publisher


def test_extractor_exit_line_adds_up_with_a_frame_waiting_at_the_stop(ros, spawn):
    node = spawn("clidd-extractor", *RANDOM_CPU, *RELIABLE_ARGS)
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = publish_to(ros, node, Image, "image")
    bad = image_msg(scene(), "mono8", sec=0)
    bad.encoding = "16UC7"
    pub.publish(bad)
    wait_for_diagnostics(diagnostics, "extractor", lambda v: v.get("malformed") == "1")
    big = scene(1440, 1920)  # about a second a frame here: the later images wait or drop
    for sec in range(1, 5):
        pub.publish(image_msg(big, "mono8", sec=sec))
    wait_for_diagnostics(diagnostics, "extractor", lambda v: v.get("received") == "5")
    counts = exit_counts(node, "clidd-extractor")  # while the first big image is in progress
    assert counts["received"] == 5 and counts["lost_in_transport"] == 0
    assert counts["received"] == (counts["processed"] + counts["dropped"]
                                  + counts["malformed"] + counts["failed"]), counts
    assert counts["malformed"] == 1 and counts["dropped"] >= 1


def test_matcher_exit_line_adds_up_with_a_frame_waiting_at_the_stop(ros, spawn):
    node = spawn("clidd-matcher", *RELIABLE_ARGS)
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = publish_to(ros, node, PointCloud2, "features")
    rng = np.random.default_rng(0)
    keypoints = rng.uniform(0, 640, (4096, 2)).astype(np.float32)  # ~1 s a match here
    descriptors = rng.normal(size=(4096, 48)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    poisoned = features_msg(keypoints, descriptors, "A48", sec=1)
    poisoned.data = with_nan_every_7th_float(poisoned.data)
    for msg in (features_msg(keypoints, descriptors, "A48", sec=0), poisoned):
        pub.publish(msg)
        wait_for_diagnostics(diagnostics, "matcher", lambda v, sec=msg.header.stamp.sec:
                             int(v.get("unpaired", 0)) + int(v.get("malformed", 0)) == sec + 1)
    for sec in range(2, 6):
        pub.publish(features_msg(keypoints, descriptors, "A48", sec=sec))
    wait_for_diagnostics(diagnostics, "matcher", lambda v: v.get("received") == "6")
    counts = exit_counts(node, "clidd-matcher")
    assert counts["received"] == 6 and counts["lost_in_transport_features"] == 0
    # Sequential: the first frame is unpaired, each later one matched (or refused) or lost.
    assert counts["received"] == (counts["matched"] + counts["incompatible"]
                                  + counts["unpaired"] + counts["dropped"]
                                  + counts["malformed"] + counts["failed"]), counts
    assert (counts["unpaired"], counts["malformed"]) == (1, 1) and counts["dropped"] >= 1


def test_matcher_pair_mode_exit_line_adds_up(ros, spawn):
    """Pair mode counts messages in ``received`` and ``unpaired``, pairs in the outcomes:
    received = 2 x (matched + incompatible + dropped + malformed + failed) + unpaired, with
    the messages still waiting for a partner at exit counted as unpaired."""
    node = spawn("clidd-matcher", "-p", "mode:=pair", *RELIABLE_ARGS)
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pubs = [publish_to(ros, node, PointCloud2, f"features{side}") for side in "01"]
    rng = np.random.default_rng(1)
    keypoints = rng.uniform(0, 640, (256, 2)).astype(np.float32)
    descriptors = rng.normal(size=(256, 48)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    for sec in range(3):  # three pairs, then one frame on side 0 whose partner never comes
        for pub in pubs:
            pub.publish(features_msg(keypoints, descriptors, "A48", sec=sec))
    pubs[0].publish(features_msg(keypoints, descriptors, "A48", sec=10))
    wait_for_diagnostics(diagnostics, "matcher", lambda v: v.get("received") == "7")
    counts = exit_counts(node, "clidd-matcher")
    pairs = (counts["matched"] + counts["incompatible"] + counts["dropped"]
             + counts["malformed"] + counts["failed"])
    assert counts["received"] == 7 == 2 * pairs + counts["unpaired"], counts
    assert counts["unpaired"] == 1, counts


def test_vo_exit_line_adds_up(ros, spawn):
    node = spawn("clidd-vo", "-p", "diagnostics_period:=0.1")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = publish_to(ros, node, PointCloud2, "matches")
    info_pub = ros.publisher(CameraInfo, "camera_info", 1)
    wait_for_diagnostics(diagnostics, "vo", lambda v: info_pub.publish(camera_info()) or
                         v.get("camera_info") == "ok")
    pixels0, pixels1, _ = correspondences(motion(degrees=0.0, translation=(0.0, 0.0, 0.5)))
    malformed = matches(pixels0, pixels1, 2, 3)
    malformed.fields = [f for f in malformed.fields if f.name != "y0"]
    poisoned = matches(pixels0, pixels1, 3, 4)
    poisoned.data = with_nan_every_7th_float(poisoned.data)
    burst = [matches(pixels0, pixels1, 0, 1), matches(pixels0, pixels1, 1, 2), malformed,
             poisoned, matches(pixels0[:6], pixels1[:6], 4, 5)]
    for msg in burst:
        pub.publish(msg)
    wait_for_diagnostics(diagnostics, "vo", lambda v: int(v.get("received", 0)) == len(burst))
    counts = exit_counts(node, "clidd-vo")
    assert counts["received"] == (counts["tracked"] + counts["failures"] + counts["dropped"]
                                  + counts["failed"]), counts
    assert (counts["tracked"], counts["failures"]) == (2, 3)
