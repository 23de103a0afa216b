"""Camera rigs in the nodes: real rclpy, real DDS, a domain of each test's own. The extractor
batching the cameras of one instant, in this process and as its own process fed by the
rendered rig bags (bags/rig_room, bags/stereo_room) through `clidd-bag play`'s player; the
matcher's mode rig on the stereo bag."""
from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import test_nodes_process  # noqa: E402
from bag_helpers import BAGS, read_topic, stamp_ns  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import Image, PointCloud2  # noqa: E402
from test_nodes import (  # noqa: E402
    TIMEOUT,
    diagnostics_values,
    image_msg,
    publish_until,
    wait_for_diagnostics,
    wait_until,
)
from test_nodes_counting import exit_counts  # noqa: E402
from test_rig import assert_same_features  # noqa: E402

from clidd_ros.bagtools import fixtures  # noqa: E402
from clidd_ros.nodes.body import StartupError  # noqa: E402
from clidd_ros.pipeline import ExtractorSettings, FeaturePipeline  # noqa: E402
from msg_adapters import pointcloud2_to_features, pointcloud2_to_matches  # noqa: E402

spawn = test_nodes_process.spawn  # that file's fixture, shared
CPU = [Parameter("device", value="cpu"), Parameter("max_keypoints", value=200),
       Parameter("diagnostics_period", value=0.2)]
SHIPPED = ExtractorSettings(device="cpu", max_keypoints=200)  # what the nodes run here
STEREO, RIG = BAGS / "stereo_room", BAGS / "rig_room"


def rig_extractor(ros, *overrides: Parameter):
    from clidd_ros.nodes.extractor_node import make_node

    return ros.add(make_node(ros.context, parameter_overrides=[*CPU, *overrides]))


def cameras_param(*names: str) -> Parameter:
    return Parameter("cameras", value=list(names))


def test_one_set_goes_through_the_network_as_one_batch(ros):
    """Three cameras whose stamps are 0, 3 and 6 ms apart (sync_slop 10 ms): one batch of
    three, each camera's features on its own topic with its own header, equal to the image
    extracted alone; per-camera and batch diagnostics."""
    names = ("cam0", "cam1", "cam2")
    # Reliable, and each reader matched both ways before the first set: a best-effort image lost
    # in DDS, or sent before its reader matched, leaves a set of two (unsynced, batch size 2).
    node = rig_extractor(ros, cameras_param(*names), Parameter("qos_reliability", value="reliable"),
                         Parameter("qos_depth", value=10))
    features = {cam: ros.collect(PointCloud2, f"{cam}/features") for cam in names}
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pubs = {cam: ros.publisher(Image, f"{cam}/image", 10) for cam in names}
    readers = [sub for sub in node.subscriptions if sub.topic_name.endswith("/image")]
    assert len(readers) == 3 and wait_until(
        lambda: all(sub.get_publisher_count() > 0 for sub in readers)), "a reader never matched"
    images = fixtures.render_rig_frame("rig_room", 0, width=160, height=128)
    msgs = {}
    for k, cam in enumerate(names):
        msgs[cam] = image_msg(images[k], "mono8", sec=7, frame_id=f"{cam}_optical")
        msgs[cam].header.stamp.nanosec = 3_000_000 * k

    class WholeSet:  # publish_until on the set
        def publish(self, _):
            for cam in names:
                pubs[cam].publish(msgs[cam])

    publish_until(WholeSet(), None, features["cam2"])
    assert wait_until(lambda: all(features[cam] for cam in names))
    pipeline = FeaturePipeline(SHIPPED)
    for k, cam in enumerate(names):
        decoded = pointcloud2_to_features(features[cam][-1])
        assert decoded.stamp == (7, 3_000_000 * k) and decoded.frame_id == f"{cam}_optical"
        assert_same_features(decoded, pipeline.process(msgs[cam]).features)
    values = wait_for_diagnostics(diagnostics, "extractor",
                                  lambda v: int(v.get("batches", 0)) >= 1)
    assert float(values["batch_size_p50"]) == 3.0, values
    assert float(values["batch_latency_p50_ms"]) > 0 and values["cameras"] == "cam0 cam1 cam2"
    for cam in names:
        part = diagnostics_values(diagnostics, f"extractor {cam}")
        assert int(part["processed"]) >= 1 and part["unsynced"] == "0", part


def test_a_camera_whose_partners_do_not_come_is_processed_alone_and_counted(ros):
    rig_extractor(ros, cameras_param("cam0", "cam1"), Parameter("sync_timeout", value=0.05),
                  Parameter("weights", value="random"))
    features = ros.collect(PointCloud2, "cam0/features")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(Image, "cam0/image", qos_profile_sensor_data)
    (image, *_) = fixtures.render_rig_frame("rig_room", 0, width=160, height=128)
    publish_until(pub, image_msg(image, "mono8", sec=3), features)
    assert pointcloud2_to_features(features[-1]).stamp == (3, 500)
    part = wait_for_diagnostics(diagnostics, "extractor cam0",
                                lambda v: int(v.get("processed", 0)) >= 1)
    assert int(part["unsynced"]) >= int(part["processed"]) >= 1, part
    assert diagnostics_values(diagnostics, "extractor cam1")["received"] == "0"


@pytest.mark.parametrize("node,overrides,words", [
    ("extractor", {"cameras": ["cam0", "cam1", "cam0"]}, "'cam0' given more than once"),
    ("extractor", {"cameras": ["cam0", "front/left"]}, "'front/left' is not a camera name"),
    ("matcher", {"mode": "rig", "cameras": ["cam0", "cam1"], "pairs": ["cam0:cam9"]},
     "'cam9', which is not among cameras"),
    ("matcher", {"mode": "rig", "pairs": [""]}, "nothing to match"),
    ("matcher", {"mode": "rig", "pairs": ["cam1:cam0", "cam0:cam1"]}, "given twice"),
])
def test_bad_rig_parameters_refuse_to_start_naming_the_problem(ros, node, overrides, words):
    from clidd_ros.nodes import extractor_node, matcher_node

    module = extractor_node if node == "extractor" else matcher_node
    params = [Parameter(name, value=value) for name, value in overrides.items()]
    with pytest.raises(StartupError, match=re.escape(words)):
        module.make_node(ros.context, parameter_overrides=[
            *(CPU if node == "extractor" else []), *params])


# ------------------------------------------------------------------------- bag replay

def play(bag, tmp_path, rate: float):
    """`clidd-bag play`'s player (clidd_ros.rosio.bags.play) in its own process, waiting
    for the node's image subscriptions first."""
    log = open(tmp_path / f"play-{bag.name}.log", "w")
    code = ("from clidd_ros.rosio.bags import play; "
            f"play({str(bag)!r}, rate={rate}, wait_for_subscribers=60.0, start_delay=1.0)")
    return subprocess.Popen([sys.executable, "-c", code], stdout=log, stderr=subprocess.STDOUT)


def bag_images(bag, cam: str) -> dict[int, object]:
    return {stamp_ns(msg.header): msg for _, msg in read_topic(bag, f"/{cam}/image")}


def assert_adds_up(counts: dict[str, int], cam: str, frames: int) -> None:
    c = {key.split(".", 1)[1]: v for key, v in counts.items() if key.startswith(f"{cam}.")}
    assert c["received"] == c["processed"] + c["dropped"] + c["malformed"] + c["failed"], c
    assert c["received"] + c["lost_in_transport"] <= frames and c["malformed"] == 0, c


def test_rig_bag_replayed_into_one_batching_extractor_process(ros, spawn, tmp_path):
    """bags/rig_room (4 cameras, stamps 2 ms apart) at half speed: sets of four, each
    camera's features with its image's header, equal to offline single-image extraction;
    the exit line adds up per camera."""
    names = [f"cam{k}" for k in range(4)]
    node = spawn("clidd-extractor", "-p", "device:=cpu", "-p", "max_keypoints:=200",
                 "-p", f"cameras:=[{','.join(names)}]", "-p", "diagnostics_period:=0.2")
    features = {cam: ros.collect(PointCloud2, f"{cam}/features", 50) for cam in names}
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    ros.wait_for_publisher("cam3/features")
    frames = fixtures.FIXTURES["rig_room"][1]
    player = play(RIG, tmp_path, rate=0.5)
    assert player.wait(120) == 0
    assert wait_until(lambda: len(features["cam3"]) >= frames // 2), node.output()
    values = wait_for_diagnostics(diagnostics, "extractor", lambda v: int(v.get("sets", 0)) >= 1)
    assert float(values["batch_size_p50"]) == 4.0, values
    pipeline = FeaturePipeline(SHIPPED)
    for cam in names:
        images = bag_images(RIG, cam)
        got = [pointcloud2_to_features(msg) for msg in features[cam]]
        assert len(got) >= frames // 2, (cam, len(got))
        for decoded in got:
            stamp = decoded.stamp[0] * 1_000_000_000 + decoded.stamp[1]
            assert stamp in images and decoded.frame_id == f"{cam}_optical"
        last = got[-1]
        single = pipeline.process(images[last.stamp[0] * 1_000_000_000 + last.stamp[1]])
        assert_same_features(last, single.features)
    counts = exit_counts(node, "clidd-extractor")
    for cam in names:
        assert_adds_up(counts, cam, frames)


def test_stereo_bag_through_the_rig_extractor_and_the_rig_matcher(ros, spawn, tmp_path):
    """bags/stereo_room (rectified, 0.12 m baseline): the matcher's mode rig matches the left
    and right features of each instant (same stamps; rectified: the same rows, positive
    disparity) and, with sequential, each camera's consecutive frames."""
    extractor = spawn("clidd-extractor", "-p", "device:=cpu", "-p", "max_keypoints:=300",
                      "-p", "cameras:=[cam0,cam1]")
    matcher = spawn("clidd-matcher", "-p", "mode:=rig", "-p", "pairs:=[\"cam0:cam1\"]",
                    "-p", "sequential:=true", "-p", "method:=mnn", "-p", "threshold:=0.8")
    stereo = ros.collect(PointCloud2, "cam0/cam1/matches", 50)
    sequential = ros.collect(PointCloud2, "cam1/matches", 50)
    ros.wait_for_publisher("cam0/cam1/matches")
    assert wait_until(lambda: ros.probe.count_subscribers("cam1/features") >= 1)
    frames = fixtures.FIXTURES["stereo_room"][1]
    player = play(STEREO, tmp_path, rate=0.5)
    assert player.wait(120) == 0
    assert wait_until(lambda: len(stereo) >= frames // 2 and len(sequential) >= frames // 3,
                      TIMEOUT), (len(stereo), len(sequential), matcher.output())
    stamps = set(bag_images(STEREO, "cam0"))
    dy, disparity = [], []
    for msg in stereo:
        decoded = pointcloud2_to_matches(msg)
        assert decoded.stamp0 == decoded.stamp1 and decoded.frame_id0 == "cam0_optical"
        assert stamp_ns(decoded.header) in stamps and decoded.header.frame_id == "cam1_optical"
        dy.append(decoded.keypoints0[:, 1] - decoded.keypoints1[:, 1])
        disparity.append(decoded.keypoints0[:, 0] - decoded.keypoints1[:, 0])
    dy, disparity = np.concatenate(dy), np.concatenate(disparity)
    assert len(dy) > 20 * len(stereo)
    assert np.mean(np.abs(dy) <= 1.5) > 0.8, np.percentile(np.abs(dy), [50, 80, 90])
    # depths of 2-7 m: fx * B / Z = 5-17 px
    assert 3.0 < np.median(disparity) < 20.0, np.percentile(disparity, [10, 50, 90])
    for msg in sequential:
        decoded = pointcloud2_to_matches(msg)
        assert stamp_ns(decoded.header) > decoded.stamp0[0] * 1_000_000_000 + decoded.stamp0[1]
    counts = exit_counts(matcher, "clidd-matcher")
    for cam in ("cam0", "cam1"):
        assert_adds_up(counts, cam, frames)
    assert counts["cam0:cam1.matched"] >= len(stereo)
    assert counts["cam1:sequential.matched"] >= 1
    assert counts["matched"] == sum(counts[f"{name}.matched"] for name in (
        "cam0:sequential", "cam1:sequential", "cam0:cam1")), counts
    extractor_counts = exit_counts(extractor, "clidd-extractor")
    for cam in ("cam0", "cam1"):
        assert_adds_up(extractor_counts, cam, frames)


def test_bench_node_cameras_runs_the_rig_and_the_single_camera_processes(tmp_path, ros_domain_id):
    """`clidd-bench node --cameras 2`, tiny: both configurations ran, every image accounted
    for (processed, or counted as not processed), the report written. No speed is asserted."""
    from clidd_ros.benchmarks import node as bench_node
    from clidd_ros.tools.bench_cli import build_parser

    args = build_parser().parse_args([
        "node", "--cameras", "2", "--width", "160", "--height", "128", "--keypoints", "64",
        "--seconds", "1", "--camera-rate", "5", "--weights", "random", "--out", str(tmp_path)])
    assert bench_node.run(args) == 0
    report = (tmp_path / "rig2.md").read_text()
    for what in ("one rig extractor (one batch per set)", "2 single-camera extractor processes"):
        line = re.search(re.escape(what) + r" .*?: ([\d.]+) features/s of ([\d.]+) images/s in, "
                         r"(\d+) of (\d+) not processed, latency p50 ([\d.]+) ms", report)
        assert line, report
        assert int(line.group(4)) == 10 and int(line.group(3)) <= 10 and float(line.group(5)) > 0
    assert "load average" in report
