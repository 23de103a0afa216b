"""Managed (lifecycle) nodes: each node process started with ``managed:=true``, its transitions
driven from this process through the real ``change_state`` / ``get_state`` services (what
``ros2 lifecycle set`` / ``get`` call), with data flowing only while it is ``active``."""
from __future__ import annotations

import gc
import re
import signal
import time
import weakref

import pytest

rclpy = pytest.importorskip("rclpy")

import test_nodes_process  # noqa: E402
from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.msg import Log  # noqa: E402
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402
from test_nodes import (  # noqa: E402
    RANDOM_CPU,
    TIMEOUT,
    features_msg,
    image_msg,
    publish_until,
    scene,
    shifted_crops,
    wait_until,
)
from test_nodes_process import RANDOM_CPU as RANDOM_CPU_ARGS  # noqa: E402
from test_nodes_process import NodeProcess  # noqa: E402
from test_vo import correspondences, motion  # noqa: E402
from test_vo_node import camera_info, matches  # noqa: E402

from msg_adapters import pointcloud2_to_features, pointcloud2_to_matches  # noqa: E402

SUCCESS = TransitionCallbackReturn.SUCCESS
spawn = test_nodes_process.spawn  # that file's fixture, shared
MANAGED = ["-p", "managed:=true"]
ATTEMPT_TIMEOUT = 10.0  # one service call's wait before it is asked again
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)  # the vo's `matches`
# Transitions by label, as `ros2 lifecycle set NODE LABEL` sends them.
CONFIGURE, CLEANUP, ACTIVATE, DEACTIVATE = "configure", "cleanup", "activate", "deactivate"


class Lifecycle:
    """One node's lifecycle services, called from the test's probe node (another process)."""

    def __init__(self, ros, node_name: str):
        self._change = ros.probe.create_client(ChangeState, f"{node_name}/change_state")
        self._get = ros.probe.create_client(GetState, f"{node_name}/get_state")
        assert self._change.wait_for_service(TIMEOUT) and self._get.wait_for_service(TIMEOUT)

    @staticmethod
    def _call(client, request, took_effect=lambda: False):
        """The reply, asking again when it is lost: ``wait_for_service`` is true once the
        server reads requests, which can be before its reply writer has matched this client's
        reader (a reply then never arrives). A request that ``took_effect()`` is not sent again
        (None is returned)."""
        deadline = time.monotonic() + TIMEOUT
        while True:
            future = client.call_async(request)
            if wait_until(future.done, ATTEMPT_TIMEOUT):
                return future.result()
            client.remove_pending_request(future)
            if took_effect():
                return None
            assert time.monotonic() < deadline, f"no reply from {client.srv_name}"

    def state(self) -> str:
        return self._call(self._get, GetState.Request()).current_state.label

    def change(self, transition: str, took_effect=None) -> bool:
        """Whether ``transition`` succeeded; a lost reply counts as success when the state has
        moved (or ``took_effect()``)."""
        if took_effect is None:
            before = self.state()
            took_effect = lambda: self.state() != before  # noqa: E731
        request = ChangeState.Request(transition=Transition(label=transition))
        reply = self._call(self._change, request, took_effect)
        return True if reply is None else reply.success

    def go(self, transition: str, expected_state: str) -> None:
        assert self.change(transition), f"{transition} failed"
        assert self.state() == expected_state

    def shutdown(self, node: NodeProcess, prog: str) -> None:
        """The shutdown transition from the current state: the process then exits with 0."""
        assert self.change("shutdown", took_effect=lambda: node.proc.poll() is not None)
        assert node.proc.wait(TIMEOUT) == 0, node.output()
        assert f"{prog}: stopped;" in node.output()


def stays_quiet(publish, received: list, count: int = 8) -> None:
    """``publish(i)`` ``count`` times, 0.1 s apart: nothing may arrive in ``received``."""
    before = len(received)
    for index in range(count):
        publish(index)
        time.sleep(0.1)
    time.sleep(0.5)
    assert len(received) == before, "published outside the active state"


def wait_until_subscribers(publisher, count: int) -> None:
    """Until ``publisher`` is matched with ``count`` readers (activate creates a node's
    readers, deactivate destroys them)."""
    assert wait_until(lambda: publisher.get_subscription_count() == count), \
        f"{publisher.get_subscription_count()} readers, not {count}"


def test_extractor_publishes_only_while_active(ros, spawn):
    """unconfigured -> inactive -> active -> inactive -> active -> inactive -> unconfigured ->
    inactive -> finalized; images all along, features only in the active stretches."""
    node = spawn("clidd-extractor", *RANDOM_CPU_ARGS, *MANAGED)
    features = ros.collect(PointCloud2, "features")
    images = ros.probe.create_publisher(Image, "image", qos_profile_sensor_data)
    life = Lifecycle(ros, "/clidd_extractor")
    image = scene(120, 160)

    def publish(sec: int):
        return lambda index: images.publish(image_msg(image, "mono8", sec=sec + index))

    assert life.state() == "unconfigured"
    stays_quiet(publish(0), features)
    life.go(CONFIGURE, "inactive")
    assert "started with A48" in node.output()
    stays_quiet(publish(100), features)
    assert ros.probe.count_publishers("features") == 0  # created by activate only

    life.go(ACTIVATE, "active")
    wait_until_subscribers(images, 1)
    publish_until(images, image_msg(image, "mono8", sec=200), features)
    assert pointcloud2_to_features(features[-1]).stamp == (200, 500)

    life.go(DEACTIVATE, "inactive")
    wait_until_subscribers(images, 0)
    stays_quiet(publish(300), features)
    life.go(ACTIVATE, "active")  # the network stayed loaded: no second load
    wait_until_subscribers(images, 1)
    publish_until(images, image_msg(image, "mono8", sec=400), features)
    assert node.output().count("started with") == 1

    life.go(DEACTIVATE, "inactive")
    life.go(CLEANUP, "unconfigured")
    wait_until_subscribers(images, 0)
    stays_quiet(publish(500), features)
    life.go(CONFIGURE, "inactive")  # loads again
    assert node.output().count("started with") == 2
    life.shutdown(node, "clidd-extractor")

    secs = {msg.header.stamp.sec for msg in features}
    assert secs and all(200 <= sec < 300 or 400 <= sec < 500 for sec in secs), sorted(secs)


def test_bad_weights_fail_configure_until_fixed_through_the_parameter_service(ros, spawn):
    node = spawn("clidd-extractor", *MANAGED, "-p", "weights:=/nonexistent/A48.pt",
                 "-p", "device:=cpu")
    rosout = ros.collect(Log, "/rosout")
    life = Lifecycle(ros, "/clidd_extractor")
    assert not life.change(CONFIGURE)
    assert life.state() == "unconfigured"
    # The reason goes to the log and /rosout (ChangeState's reply has no text).
    assert wait_until(lambda: any(
        msg.level == Log.ERROR and "configure failed" in msg.msg
        and "/nonexistent/A48.pt" in msg.msg for msg in rosout)), [m.msg for m in rosout]
    assert "Traceback" not in node.output() and node.proc.poll() is None

    # The parameters stay declared: fixed through the parameter service, configure succeeds.
    result = ros.set_parameters("/clidd_extractor", [Parameter("weights", value="random")])
    assert result.successful, result.reason
    life.go(CONFIGURE, "inactive")
    life.go(ACTIVATE, "active")
    features = ros.collect(PointCloud2, "features")
    images = ros.publisher(Image, "image", qos_profile_sensor_data)
    publish_until(images, image_msg(scene(120, 160), "mono8", sec=7), features)
    assert "weights random" in node.output()
    life.shutdown(node, "clidd-extractor")


def test_matcher_and_vo_reach_active_and_back(ros, spawn):
    """features -> matcher -> matches, and matches -> vo -> odom: each only while active."""
    matcher = spawn("clidd-matcher", *MANAGED)
    vo = spawn("clidd-vo", *MANAGED)
    matcher_life = Lifecycle(ros, "/clidd_matcher")
    vo_life = Lifecycle(ros, "/clidd_vo")
    matched = ros.collect(PointCloud2, "matches")  # one reader of `matches` is this test's
    odom = ros.collect(Odometry, "odom")
    features = ros.probe.create_publisher(PointCloud2, "features", qos_profile_sensor_data)
    matches_pub = ros.probe.create_publisher(PointCloud2, "matches", RELIABLE)
    info_pub = ros.probe.create_publisher(CameraInfo, "camera_info", 1)
    (kp0, d0), (kp1, d1) = shifted_crops(shift=(7.0, -4.0))
    pixels0, pixels1, _ = correspondences(motion(degrees=0.0, translation=(0.0, 0.0, 0.5)))

    def publish_features(index: int) -> None:
        keypoints, descriptors = (kp0, d0) if index % 2 else (kp1, d1)
        features.publish(features_msg(keypoints, descriptors, "A48", sec=100 + index))

    class Step:  # camera_info, then one matches message (for publish_until)
        def publish(self, msg) -> None:
            info_pub.publish(camera_info())
            matches_pub.publish(msg)

    for life in (matcher_life, vo_life):
        assert life.state() == "unconfigured"
        life.go(CONFIGURE, "inactive")
    stays_quiet(publish_features, matched)

    matcher_life.go(ACTIVATE, "active")
    assert wait_until(lambda: features.get_subscription_count() > 0)
    publish_until(features, features_msg(kp0, d0, "A48", sec=1), matched)
    # one best-effort message may be lost in DDS (a copy pairs 2 with 2: stamp1 is still 2)
    publish_until(features, features_msg(kp1, d1, "A48", sec=2), matched)
    assert pointcloud2_to_matches(matched[-1]).stamp1 == (2, 0)
    matcher_life.go(DEACTIVATE, "inactive")
    wait_until_subscribers(features, 0)
    stays_quiet(publish_features, matched)

    stays_quiet(lambda index: Step().publish(matches(pixels0, pixels1, index, index + 1)),
                odom)
    vo_life.go(ACTIVATE, "active")
    wait_until_subscribers(matches_pub, 2)
    publish_until(Step(), matches(pixels0, pixels1, 10, 11), odom)
    vo_life.go(DEACTIVATE, "inactive")
    wait_until_subscribers(matches_pub, 1)
    stays_quiet(lambda index: Step().publish(matches(pixels0, pixels1, 20 + index, 21 + index)),
                odom)

    matcher_life.go(ACTIVATE, "active")  # and back once more, down to unconfigured
    matcher_life.go(DEACTIVATE, "inactive")
    matcher_life.go(CLEANUP, "unconfigured")
    matcher_life.shutdown(matcher, "clidd-matcher")
    vo_life.go(ACTIVATE, "active")  # SIGINT while active: as unmanaged, a clean exit
    assert vo.stop(signal.SIGINT) == 0, vo.output()
    assert re.search(r"clidd-vo: stopped; counted received [1-9]", vo.output()), vo.output()


def test_managed_parameter_picks_the_base_class_and_cleanup_frees_the_network(ros):
    """In-process: managed:=false (the default) is a plain Node with no lifecycle services,
    configured and active at once; managed:=true a LifecycleNode that loads only on
    configure and drops the network on cleanup."""
    from clidd_ros.nodes.extractor_node import make_node

    plain = ros.add(make_node(ros.context, parameter_overrides=list(RANDOM_CPU)))
    assert not isinstance(plain, LifecycleNode) and plain.active
    services = {name for name, _ in plain.get_service_names_and_types_by_node(
        plain.get_name(), plain.get_namespace())}
    assert services and not any(name.endswith("/change_state") for name in services)
    # Out of the executor first: its thread must not be adding entities to a wait set while
    # close() destroys them (rclpy's InvalidHandle in the spin thread).
    ros.nodes.remove(plain)
    ros.executor.remove_node(plain)
    time.sleep(0.2)  # the spin thread wakes and builds its next wait set without the node
    plain.close()
    plain.destroy_node()

    node = make_node(ros.context, parameter_overrides=[
        *RANDOM_CPU, Parameter("managed", value=True)])
    assert isinstance(node, LifecycleNode)
    assert node.pipeline is None and not node.has_parameter("weights")
    assert node.trigger_configure() == SUCCESS
    model = weakref.ref(node.pipeline.extractor.model)
    assert node.trigger_cleanup() == SUCCESS
    gc.collect()
    assert node.pipeline is None and model() is None
    assert node.get_parameter("managed").value is True
    assert node.trigger_shutdown() == SUCCESS and node.finished.done()
    node.destroy_node()
