"""Extractor and matcher nodes in this process: real rclpy, real DDS, a domain of their own.

The harness (``Ros``, image and features builders) is shared with test_nodes_process.py.
"""
from __future__ import annotations

import pickle
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image, PointCloud2  # noqa: E402
from test_pipeline import scene, shifted_crops  # noqa: E402

from msg_adapters import (  # noqa: E402
    features_to_pointcloud2,
    numpy_to_image,
    pointcloud2_to_features,
    pointcloud2_to_matches,
)

TIMEOUT = 30.0  # DDS discovery on a loaded machine can take seconds
RANDOM_CPU = [Parameter("weights", value="random"), Parameter("device", value="cpu")]


def wait_until(predicate, timeout: float = TIMEOUT, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())


class Ros:
    """A private rclpy context with a probe node, spun on a background executor."""

    def __init__(self, domain_id: int):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.probe = Node("test_probe", context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.executor.add_node(self.probe)
        self.nodes = []
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def publisher(self, msg_type, topic: str, qos=10):
        """A publisher that already reaches at least one subscriber."""
        publisher = self.probe.create_publisher(msg_type, topic, qos)
        assert wait_until(lambda: publisher.get_subscription_count() > 0), \
            f"nobody subscribed to {topic}"
        return publisher

    def collect(self, msg_type, topic: str, qos=10) -> list:
        received: list = []
        self.probe.create_subscription(msg_type, topic, received.append, qos)
        return received

    def wait_for_publisher(self, topic: str) -> None:
        assert wait_until(lambda: self.probe.count_publishers(topic) > 0), \
            f"nobody publishes {topic}"

    def set_parameters(self, node_name: str, parameters: list[Parameter]):
        """The SetParametersResult of one parameter through the set_parameters service (what
        `ros2 param set` calls), or of several set together by set_parameters_atomically."""
        client = AsyncParameterClient(self.probe, node_name)
        assert client.wait_for_services(TIMEOUT), f"no parameter services for {node_name}"
        if len(parameters) == 1:
            future = client.set_parameters(parameters)
            assert wait_until(future.done, TIMEOUT)
            return future.result().results[0]
        future = client.set_parameters_atomically(parameters)
        assert wait_until(future.done, TIMEOUT)
        return future.result().result

    def close(self) -> None:
        self.executor.shutdown()
        for node in self.nodes:
            node.close()
            node.destroy_node()
        self.probe.destroy_node()
        rclpy.shutdown(context=self.context)


def diagnostics_values(messages: list, task: str) -> dict[str, str]:
    """Key/values of the newest /diagnostics status whose name ends with ``: task``."""
    for array in reversed(messages):
        for status in array.status:
            if status.name.endswith(f": {task}"):
                return {kv.key: kv.value for kv in status.values}
    return {}


def wait_for_diagnostics(messages: list, task: str, predicate) -> dict[str, str]:
    assert wait_until(lambda: predicate(diagnostics_values(messages, task))), \
        f"diagnostics never satisfied the condition: {diagnostics_values(messages, task)}"
    return diagnostics_values(messages, task)


def image_msg(image: np.ndarray, encoding: str, sec: int = 1, frame_id: str = "camera"):
    msg = numpy_to_image(image, encoding)
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, 500
    msg.header.frame_id = frame_id
    return msg


def features_msg(keypoints, descriptors, variant: str, sec: int, frame_id: str = "camera"):
    msg = features_to_pointcloud2(keypoints, np.zeros(len(keypoints), np.float32), descriptors,
                                  None, variant)
    msg.header.stamp.sec = sec
    msg.header.frame_id = frame_id
    return msg


def extractor(ros: Ros, *overrides: Parameter, namespace: str = ""):
    from clidd_ros.nodes.extractor_node import make_node

    return ros.add(make_node(ros.context, namespace=namespace,
                             parameter_overrides=[*RANDOM_CPU, *overrides]))


def matcher(ros: Ros, *overrides: Parameter):
    from clidd_ros.nodes.matcher_node import make_node

    return ros.add(make_node(ros.context, parameter_overrides=list(overrides)))


def publish_until(publisher, msg, received: list, period: float = 0.5) -> None:
    """Publish ``msg`` until ``received`` grows: the first messages after discovery may reach a
    reader that has not matched the writer yet and be lost, so tests never count on them."""
    count = len(received)
    _publish_until(publisher, msg, lambda: len(received) > count, period)


def publish_until_answered(publisher, msg, received: list, period: float = 0.5):
    """Publish ``msg`` until a message with its header stamp comes back, and return that one:
    a best-effort message may be lost on the way, and late answers to earlier messages (other
    stamps: give each step its own) may still arrive, so the newest one need not be its answer."""
    stamp = msg.header.stamp

    def answer():
        return next((m for m in reversed(received) if m.header.stamp == stamp), None)

    _publish_until(publisher, msg, lambda: answer() is not None, period)
    return answer()


def _publish_until(publisher, msg, done, period: float) -> None:
    deadline = time.monotonic() + TIMEOUT
    while not done():
        assert time.monotonic() < deadline, "nothing came back"
        publisher.publish(msg)
        wait_until(done, period)


def wait_until_matched(node, topic: str, readers: int, what: str) -> None:
    """Until ``node``'s writer on ``topic`` is matched with ``readers`` readers: matched, not
    only seen in the graph, since a reader that discovery has announced but the writer has not
    matched yet misses what is published meanwhile."""
    writer = next(p for p in node.publishers if p.topic_name == topic)
    assert wait_until(lambda: writer.get_subscription_count() >= readers), \
        f"{what} never subscribed to {topic}"


def next_features(received: list, count_before: int):
    assert wait_until(lambda: len(received) > count_before), "no features message arrived"
    return pointcloud2_to_features(received[-1])


# ------------------------------------------------------------------------- extractor

@pytest.mark.parametrize("encoding", ["bgr8", "mono16", "mono8"])
def test_image_in_features_out(ros, encoding):
    extractor(ros, Parameter("max_keypoints", value=200))
    features = ros.collect(PointCloud2, "features")
    gray = scene()
    image = {"bgr8": cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), "mono8": gray,
             "mono16": gray.astype(np.uint16) * 257}[encoding]
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    publish_until(pub, image_msg(image, encoding, sec=17, frame_id="cam_left"), features)
    decoded = pointcloud2_to_features(features[-1])
    assert (decoded.stamp, decoded.frame_id) == ((17, 500), "cam_left")
    assert 0 < len(decoded.keypoints) <= 200
    assert decoded.descriptors.shape[1] == 48 and decoded.variant == "A48"
    np.testing.assert_allclose(np.linalg.norm(decoded.descriptors, axis=1), 1.0, atol=1e-4)
    assert (decoded.keypoints >= 0).all() and (decoded.keypoints[:, 0] < 160).all()


def test_compressed_transport(ros):
    extractor(ros, Parameter("transport", value="compressed"))
    features = ros.collect(PointCloud2, "features")
    pub = ros.publisher(CompressedImage, "image/compressed", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    ok, jpeg = cv2.imencode(".jpg", scene())
    msg = CompressedImage(format="jpeg", data=jpeg.tobytes())
    msg.header.stamp.sec, msg.header.frame_id = 5, "cam"
    publish_until(pub, msg, features)
    decoded = pointcloud2_to_features(features[-1])
    assert decoded.stamp == (5, 0) and 0 < len(decoded.keypoints) <= 1024


def test_variant_switch_and_invalid_variant(ros):
    node = extractor(ros)
    features = ros.collect(PointCloud2, "features")
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    msg = image_msg(scene(), "mono8")
    publish_until(pub, msg, features)
    assert pointcloud2_to_features(features[-1]).descriptors.shape[1] == 48

    result = ros.set_parameters(node.get_name(), [Parameter("variant", value="N64")])
    assert result.successful, result.reason
    assert pub.get_subscription_count() == 1  # the same subscription, never re-created
    decoded = pointcloud2_to_features(publish_until_answered(
        pub, image_msg(scene(), "mono8", sec=2), features))
    assert decoded.descriptors.shape[1] == 64 and decoded.variant == "N64"

    result = ros.set_parameters(node.get_name(), [Parameter("variant", value="Z99")])
    assert not result.successful and "Z99" in result.reason and "A48" in result.reason
    assert node.get_parameter("variant").value == "N64"
    answer = publish_until_answered(pub, image_msg(scene(), "mono8", sec=3), features)
    assert pointcloud2_to_features(answer).descriptors.shape[1] == 64


def test_models_are_built_and_swapped_on_the_worker_thread(ros, monkeypatch):
    """Every torch warm-up and load runs where the frames run (NewestWorker's docstring:
    a model warmed up on a second thread made every later extraction ~1.8x slower)."""
    from clidd_ros.pipeline import FeaturePipeline

    threads = []
    load = FeaturePipeline._load

    def recording_load(settings, *args):
        threads.append(threading.current_thread().name)
        return load(settings, *args)

    monkeypatch.setattr(FeaturePipeline, "_load", staticmethod(recording_load))
    node = extractor(ros)
    result = ros.set_parameters(node.get_name(), [Parameter("variant", value="N64")])
    assert result.successful, result.reason
    assert threads == ["clidd-extractor", "clidd-extractor"]


def test_invalid_values_rejected_with_reason(ros):
    node = extractor(ros)
    name = node.get_name()
    for parameter, words in [
        (Parameter("max_keypoints", value=0), "max_keypoints"),  # IntegerRange
        (Parameter("device", value="tpu"), "tpu"),
        (Parameter("descriptor_encoding", value="fp16"), "fp16"),
        (Parameter("transport", value="compressed"), "read-only"),
        (Parameter("max_image_size", value=16), "max_image_size"),
        (Parameter("variant", value=48), "type"),
    ]:
        result = ros.set_parameters(name, [parameter])
        assert not result.successful and words in result.reason.lower(), result.reason
    assert node.pipeline.extractor.variant == "A48"
    assert node.pipeline.settings.max_keypoints == 1024


def _hostile_pickle(path: Path, marker: Path) -> None:
    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    path.write_bytes(pickle.dumps({"weight": Payload()}))


def test_bad_weights_refused_and_previous_model_kept(ros, tmp_path):
    import torch

    from clidd_ros import build_model

    node = extractor(ros)
    before = node.pipeline.extractor
    good = tmp_path / "n64.pt"
    torch.save(build_model("N64").state_dict(), good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    hostile, marker = tmp_path / "hostile.pt", tmp_path / "code-ran"
    _hostile_pickle(hostile, marker)
    wrong_layout = tmp_path / "a48_for_n64.pt"
    torch.save(build_model("A48").state_dict(), wrong_layout)

    for path in (truncated, hostile, tmp_path / "missing.pt"):
        result = ros.set_parameters(node.get_name(), [Parameter("weights", value=str(path))])
        assert not result.successful and str(path) in result.reason, result.reason
        assert node.pipeline.extractor is before
    assert not marker.exists(), "loading the weights executed code"
    result = ros.set_parameters(node.get_name(), [Parameter("variant", value="N64"),
                                                   Parameter("weights", value=str(wrong_layout))])
    assert not result.successful and "N64" in result.reason
    # What is wrong, in one line each (never torch's advice to load with weights_only=False).
    text, m64 = tmp_path / "bad.pt", tmp_path / "m64.pt"
    text.write_text("not weights\n")
    torch.save(build_model("M64").state_dict(), m64)
    for path, says in ((text, "is not a PyTorch checkpoint"), (tmp_path, "is a directory"),
                       (m64, "this is an M64 checkpoint, not A48; set variant:=M64")):
        result = ros.set_parameters(node.get_name(), [Parameter("weights", value=str(path))])
        assert not result.successful and says in result.reason, result.reason
        assert "\n" not in result.reason and "weights_only" not in result.reason
    assert node.pipeline.extractor is before and node.get_parameter("weights").value == "random"

    result = ros.set_parameters(node.get_name(), [Parameter("variant", value="N64"),
                                                   Parameter("weights", value=str(good))])
    assert result.successful, result.reason
    assert node.pipeline.extractor.descriptor_dim == 64


def test_malformed_image_counted_node_alive(ros):
    # Reliable: a best-effort message lost in DDS on a busy machine would be counted as lost,
    # not malformed, and this test is about the node's handling, not the transport.
    node = extractor(ros, Parameter("qos_reliability", value="reliable"),
                     Parameter("qos_depth", value=10))
    features = ros.collect(PointCloud2, "features")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(Image, "image", 10)
    ros.wait_for_publisher("features")
    good = image_msg(scene(), "mono8")
    publish_until(pub, good, features)
    short = image_msg(scene(), "mono8")
    short.data = short.data[:1000]
    bad_encoding = image_msg(scene(), "mono8")
    bad_encoding.encoding = "not-an-encoding"
    tiny = image_msg(scene(8, 8), "mono8")  # converts, but is below the extractor's minimum
    for sent, msg in enumerate((short, bad_encoding, tiny), start=1):
        pub.publish(msg)
        # One at a time: the worker keeps only the newest.
        assert wait_until(lambda sent=sent: node.health.counters.snapshot()["malformed"] >= sent), \
            f"the node never counted malformed image {sent}: {node.health.counters.snapshot()}"
    wait_for_diagnostics(diagnostics, "extractor", lambda v: int(v.get("malformed", 0)) >= 3)
    count = len(features)
    pub.publish(good)
    next_features(features, count)
    values = wait_for_diagnostics(diagnostics, "extractor",
                                  lambda v: int(v.get("processed", 0)) >= 2)
    assert int(values["malformed"]) == 3 and values["variant"] == "A48"
    assert values["device"] == "cpu" and values["backend"] == "torch"
    # The Extractor's own time is a part of the node's received -> published latency.
    assert 0 < float(values["extract_p50_ms"]) <= float(values["latency_p50_ms"])
    # ... and the rest of it is the node's own cost, reported beside it.
    own_p50 = float(values["own_overhead_p50_ms"])
    assert 0 < own_p50 < float(values["latency_p50_ms"])
    assert own_p50 <= float(values["own_overhead_p99_ms"])


@pytest.mark.parametrize("reliability,depth", [("best_effort", 1), ("reliable", 200)])
def test_burst_keeps_newest_and_counts_drops(ros, reliability, depth):
    """Sensor-data QoS loses the burst in DDS (counted from sequence numbers); a deep reliable
    queue delivers all of it and the worker drops all but the newest (counted too)."""
    extractor(ros, Parameter("diagnostics_period", value=0.2),
              Parameter("qos_reliability", value=reliability), Parameter("qos_depth", value=depth))
    features = ros.collect(PointCloud2, "features", 200)
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    qos = 200 if reliability == "reliable" else qos_profile_sensor_data
    # A second reader of the images in this process marks when the newest one has come out of
    # DDS: a reliable burst of 100 can take seconds to deliver (retransmissions, most likely, on
    # a loaded machine), which is transport time, not a queue in the node.
    image_arrivals: dict[int, float] = {}
    ros.probe.create_subscription(
        Image, "image", lambda msg: image_arrivals.setdefault(msg.header.stamp.sec,
                                                              time.perf_counter()), qos)
    pub = ros.publisher(Image, "image", qos)
    assert wait_until(lambda: pub.get_subscription_count() == 2), "the image reader never matched"
    ros.wait_for_publisher("features")
    image = scene(240, 320)
    publish_until(pub, image_msg(image, "mono8", sec=0), features)
    start = time.perf_counter()
    publish_until(pub, image_msg(image, "mono8", sec=0), features)
    single = time.perf_counter() - start
    primed = len(features)
    burst = [image_msg(image, "mono8", sec=i) for i in range(1, 101)]
    start = time.perf_counter()
    for msg in burst:
        pub.publish(msg)
    published = time.perf_counter() - start
    sent = len(burst)
    deadline = time.monotonic() + TIMEOUT
    # Best-effort DDS may lose the newest image itself: it is sent again (counted) until processed.
    while not wait_until(lambda: pointcloud2_to_features(features[-1]).stamp[0] == 100, 10.0):
        assert reliability == "best_effort" and time.monotonic() < deadline, \
            "the newest image was never processed"
        pub.publish(burst[-1])
        sent += 1
    done = time.perf_counter()
    newest_latency = done - start - published
    values = wait_for_diagnostics(
        diagnostics, "extractor",
        lambda v: int(v.get("processed", 0)) == len(features)
        and int(v.get("processed", 0)) + int(v.get("dropped", 0)) == int(v["received"]))
    # Every image after the first received one is accounted for: processed, dropped or lost.
    assert int(values["received"]) + int(values["lost_in_transport"]) == primed + sent
    processed = len(features) - primed
    assert processed < 100
    assert int(values["dropped"]) + int(values["lost_in_transport"]) == sent - processed
    if reliability == "reliable":
        assert int(values["lost_in_transport"]) == 0 and int(values["dropped"]) > 0
    # Newest-only: an image waits at most for the frame in progress and its own, never for a
    # queue. The node times each frame from the moment it took it out of DDS; the wall clock seen
    # from here also holds the time the executor needs to take a reliable burst (it shares the GIL
    # and, on a loaded machine, the cores), which is load and not a queue, so it is only printed.
    stamps = [pointcloud2_to_features(msg).stamp[0] for msg in features[primed:]]
    assert stamps == sorted(set(stamps)), "frames were processed out of order or twice"
    if reliability == "reliable":
        assert 100 in image_arrivals, "the probe's reliable reader never got the newest image"
    # A best-effort probe may lose the newest image that the node got: then count from publishing.
    after_delivery = done - image_arrivals.get(100, start + published)
    frame = max(single, float(values["extract_p99_ms"]) / 1e3)
    assert float(values["latency_p99_ms"]) < (3 * frame + 0.5) * 1e3, (values, frame)
    print(f"burst: single {single * 1e3:.0f} ms, published 100 in {published * 1e3:.0f} ms, "
          f"newest after {newest_latency * 1e3:.0f} ms ({after_delivery * 1e3:.0f} ms after "
          f"delivery), {values}")


def test_debug_image_drawn_only_when_enabled_or_subscribed(ros, monkeypatch):
    """features/debug_image costs nothing while nobody listens and publish_debug_image is
    false; a subscriber gets the input drawn over in bgr8 with the image's header."""
    from clidd_ros.nodes import extractor_node

    drawn = []
    draw = extractor_node.draw_keypoints
    monkeypatch.setattr(extractor_node, "draw_keypoints",
                        lambda image, keypoints: drawn.append(len(keypoints)) or draw(image,
                                                                                      keypoints))
    node = extractor(ros, Parameter("max_keypoints", value=100))
    features = ros.collect(PointCloud2, "features")
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    gray = scene(240, 320)
    publish_until(pub, image_msg(gray, "mono8", sec=1), features)
    assert drawn == []
    assert ros.set_parameters(node.get_name(),
                              [Parameter("publish_debug_image", value=True)]).successful
    publish_until(pub, image_msg(gray, "mono8", sec=2), features)
    assert drawn and drawn[-1] == len(pointcloud2_to_features(features[-1]).keypoints)
    assert ros.set_parameters(node.get_name(),
                              [Parameter("publish_debug_image", value=False)]).successful
    debug = ros.collect(Image, "features/debug_image")
    wait_until_matched(node, "/features/debug_image", 1, "the probe")
    publish_until(pub, image_msg(gray, "mono8", sec=3, frame_id="cam_debug"), debug)
    msg = debug[-1]
    assert (msg.encoding, msg.height, msg.width) == ("bgr8", 240, 320)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == \
        (3, 500, "cam_debug")
    canvas = np.frombuffer(bytes(msg.data), np.uint8).reshape(240, 320, 3)
    assert (canvas != cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)).any(), "nothing was drawn"


# ------------------------------------------------------------------------- matcher

def refuse_pairs(left, right, diagnostics: list, frame0, frame1, refusals: int = 3):
    """Publish incompatible pairs (keypoints, descriptors, variant) until the matcher reports
    ``refusals`` of them; returns its diagnostics values."""
    deadline = time.monotonic() + TIMEOUT
    sec = 0
    while int(diagnostics_values(diagnostics, "matcher").get("incompatible", 0)) < refusals:
        assert time.monotonic() < deadline, diagnostics_values(diagnostics, "matcher")
        sec += 1
        left.publish(features_msg(*frame0, sec=sec))
        right.publish(features_msg(*frame1, sec=sec))
        time.sleep(0.3)
    return diagnostics_values(diagnostics, "matcher")


def test_matcher_sequential_shifted_crop(ros):
    # Reliable: frame 2 is sent once (a copy would pair 2 with 2), and DDS must not lose it.
    matcher(ros, Parameter("qos_reliability", value="reliable"), Parameter("qos_depth", value=10))
    matches = ros.collect(PointCloud2, "matches")
    pub = ros.publisher(PointCloud2, "features", 10)
    ros.wait_for_publisher("matches")
    (kp0, d0), (kp1, d1) = shifted_crops(shift=(7.0, -4.0))
    publish_until(pub, features_msg(kp0, d0, "A48", sec=1), matches)  # frame 0 with itself
    count = len(matches)
    pub.publish(features_msg(kp1, d1, "A48", sec=2))
    assert wait_until(lambda: len(matches) > count)
    decoded = pointcloud2_to_matches(matches[-1])
    assert decoded.stamp0 == (1, 0) and decoded.stamp1 == (2, 0)
    assert len(decoded.confidence) >= 250  # 300 shared points
    np.testing.assert_allclose(decoded.keypoints0 - decoded.keypoints1,
                               np.tile([7.0, -4.0], (len(decoded.confidence), 1)), atol=1e-4)
    np.testing.assert_array_equal(kp0[decoded.indices0], decoded.keypoints0)


def test_cameras_sharing_the_features_topic_are_each_matched_with_themselves(ros, capfd):
    """Two cameras (frame_ids) interleaved on one features topic: each frame is paired with
    the previous one of its own camera, never with the other camera's, and the node says
    so once."""
    matcher(ros, Parameter("qos_reliability", value="reliable"), Parameter("qos_depth", value=10))
    matches = ros.collect(PointCloud2, "matches")
    pub = ros.publisher(PointCloud2, "features", 10)
    ros.wait_for_publisher("matches")
    shifts = {"left": (7.0, -4.0), "right": (-3.0, 5.0)}
    crops = {name: shifted_crops(shift=shift) for name, shift in shifts.items()}
    for name, ((kp0, d0), _) in crops.items():  # each camera's first frame, with itself
        publish_until(pub, features_msg(kp0, d0, "A48", sec=1, frame_id=name), matches)
    count = len(matches)
    for name, (_, (kp1, d1)) in crops.items():  # the second frames, one after the other
        pub.publish(features_msg(kp1, d1, "A48", sec=2, frame_id=name))
    assert wait_until(lambda: len(matches) >= count + 2)
    for msg in matches[count:count + 2]:
        decoded = pointcloud2_to_matches(msg)
        assert decoded.frame_id0 == decoded.frame_id1
        assert decoded.stamp0 == (1, 0) and decoded.stamp1 == (2, 0)
        np.testing.assert_allclose(decoded.keypoints0 - decoded.keypoints1,
                                   np.tile(shifts[decoded.frame_id1],
                                           (len(decoded.confidence), 1)), atol=1e-4)
    err = capfd.readouterr().err
    assert err.count("/features carries frames of 2 frame_ids ('left', 'right'): each frame "
                     "is matched with the previous one of its own frame_id") == 1, err


def test_a_second_publisher_makes_no_lost_messages(ros, capfd):
    """Each publisher numbers its own messages: a second camera on the topic (at its
    message 1 while the first is at 5) must not count as 4 lost, and the node says that it
    does not count while there are two."""
    node = extractor(ros, Parameter("qos_reliability", value="reliable"),
                     Parameter("qos_depth", value=10))
    features = ros.collect(PointCloud2, "features")
    first = ros.publisher(Image, "image", 10)
    ros.wait_for_publisher("features")
    received = lambda: node.health.counters.snapshot()["received"]  # noqa: E731
    publish_until(first, image_msg(scene(), "mono8", sec=1), features)
    for _ in range(4):
        before = received()
        first.publish(image_msg(scene(), "mono8", sec=1))
        assert wait_until(lambda before=before: received() > before)
    second = ros.publisher(Image, "image", 10)
    assert wait_until(lambda: node.count_publishers("/image") == 2)
    for publisher in (second, first, second):
        before = received()
        publisher.publish(image_msg(scene(), "mono8", sec=2))
        assert wait_until(lambda before=before: received() > before)
    assert node.health.counters.snapshot()["lost_in_transport"] == 0
    err = capfd.readouterr().err
    assert err.count("/image: 2 publishers: messages lost before reaching the node are not "
                     "counted while there is more than one (each numbers its own)") == 1, err


def test_matcher_debug_image_side_by_side_from_the_images(ros):
    """publish_debug_image: the matcher subscribes to `image`, pairs each features message
    with the image of its stamp and publishes both side by side; a pair whose image never
    came is counted, not drawn."""
    matcher(ros, Parameter("publish_debug_image", value=True),
            Parameter("diagnostics_period", value=0.2))
    debug = ros.collect(Image, "matches/debug_image")
    matches = ros.collect(PointCloud2, "matches")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    features_pub = ros.publisher(PointCloud2, "features", qos_profile_sensor_data)
    image_pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    (kp0, d0), (kp1, d1) = shifted_crops(shift=(7.0, -4.0))
    left, right = scene(200, 260, seed=1), scene(180, 300, seed=2)
    publish_until(features_pub, features_msg(kp0, d0, "A48", sec=1), matches)  # no images yet
    # one best-effort message may be lost in DDS: sent until a match comes
    publish_until(features_pub, features_msg(kp1, d1, "A48", sec=2), matches)
    values = wait_for_diagnostics(diagnostics, "matcher",
                                  lambda v: int(v.get("debug_without_images", 0)) >= 1)
    assert debug == [] and int(values["matched"]) >= 1

    images = [image_msg(image, "mono8", sec=sec) for image, sec in ((left, 10), (right, 11))]
    for msg in images:
        msg.header.stamp.nanosec = 0  # the stamps of features_msg

    def newest_pair_drawn() -> bool:  # the images, then the features with their stamps
        for msg in images:  # paced like a camera: the sensor-data reader keeps the last one
            image_pub.publish(msg)
            time.sleep(0.1)
        features_pub.publish(features_msg(kp0, d0, "A48", sec=10))
        time.sleep(0.2)  # not faster than it matches: the worker would keep only the newest
        features_pub.publish(features_msg(kp1, d1, "A48", sec=11))
        return wait_until(lambda: any(m.header.stamp.sec == 11 for m in debug), 1.0)

    assert wait_until(newest_pair_drawn, TIMEOUT, period=0.0), "no debug image of frames 10, 11"
    msg = next(m for m in debug if m.header.stamp.sec == 11)
    assert (msg.encoding, msg.height, msg.width) == ("bgr8", 200, 560)
    canvas = np.frombuffer(bytes(msg.data), np.uint8).reshape(200, 560, 3)
    assert (canvas[:200, :260] != cv2.cvtColor(left, cv2.COLOR_GRAY2BGR)).any(), \
        "no match lines drawn"
    # Frame 0's image on the left, frame 1's on the right: where no line crosses them, their
    # pixels are there unchanged (two unrelated textures agree on ~1 % of the pixels).
    assert (canvas[:200, :260] == cv2.cvtColor(left, cv2.COLOR_GRAY2BGR)).mean() > 0.2
    assert (canvas[:180, 260:] == cv2.cvtColor(right, cv2.COLOR_GRAY2BGR)).mean() > 0.2


def test_matcher_refuses_non_finite_features_as_malformed(ros, capfd):
    """NaN similarities make dual-softmax arbitrary: a features message with NaN keypoints,
    scores or descriptors is malformed (counted, the warning throttled), never matched."""
    from test_vo import with_nan_every_7th_float

    matcher(ros, Parameter("diagnostics_period", value=0.2))
    matches = ros.collect(PointCloud2, "matches")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(PointCloud2, "features", qos_profile_sensor_data)
    ros.wait_for_publisher("matches")
    (kp0, d0), (kp1, d1) = shifted_crops(shift=(7.0, -4.0))
    publish_until(pub, features_msg(kp0, d0, "A48", sec=1), matches)
    count = len(matches)
    sec = 100
    while int(diagnostics_values(diagnostics, "matcher").get("malformed", 0)) < 3:
        assert sec < 100 + 10 * TIMEOUT, diagnostics_values(diagnostics, "matcher")
        poisoned = features_msg(kp1, d1, "A48", sec=sec)
        poisoned.data = with_nan_every_7th_float(poisoned.data)
        pub.publish(poisoned)
        sec += 1
        time.sleep(0.1)  # one at a time: the worker keeps only the newest
    assert len(matches) == count
    publish_until(pub, features_msg(kp1, d1, "A48", sec=2), matches)
    decoded = pointcloud2_to_matches(matches[-1])
    assert decoded.stamp0 == (1, 0) and decoded.stamp1 == (2, 0)  # the poisoned never paired
    malformed = int(diagnostics_values(diagnostics, "matcher")["malformed"])
    warnings = capfd.readouterr().err.count("skipped a malformed features message: keypoints")
    assert 1 <= warnings < malformed


def test_matcher_counts_features_lost_in_dds_per_topic(ros):
    """A sensor-data subscription (keep last 1) loses much of a burst inside DDS; in sequential
    mode each loss widens the frame gap of a match, so it is counted, per input topic, from
    publication sequence gaps like the extractor's images."""
    matcher(ros, Parameter("diagnostics_period", value=0.2))
    matches = ros.collect(PointCloud2, "matches", 200)
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(PointCloud2, "features", qos_profile_sensor_data)
    ros.wait_for_publisher("matches")
    (kp0, d0), _ = shifted_crops()
    key = "lost_in_transport_features"

    def accounted(values) -> int:
        return int(values.get("received", 0)) + int(values.get(key, 0))

    publish_until(pub, features_msg(kp0, d0, "A48", sec=0), matches)
    time.sleep(1.0)  # a copy publish_until sent meanwhile has come by now
    before = accounted(wait_for_diagnostics(diagnostics, "matcher", lambda v: key in v))
    for sec in range(1, 101):
        pub.publish(features_msg(kp0, d0, "A48", sec=sec))
    last = features_msg(kp0, d0, "A48", sec=101)
    sent = 100

    class Counted:  # the burst's gap shows only once a later message comes through
        def publish(self, msg):
            nonlocal sent
            sent += 1
            pub.publish(msg)

    publish_until(Counted(), last, matches)
    values = wait_for_diagnostics(diagnostics, "matcher",
                                  lambda v: accounted(v) == before + sent)
    assert int(values[key]) > 0, values


def test_matcher_pair_refuses_mismatched_dimensions(ros, capfd):
    node = matcher(ros, Parameter("mode", value="pair"), Parameter("method", value="mnn"))
    matches = ros.collect(PointCloud2, "matches")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    left = ros.publisher(PointCloud2, "features0", qos_profile_sensor_data)
    right = ros.publisher(PointCloud2, "features1", qos_profile_sensor_data)
    (kp0, d0), (kp1, d1) = shifted_crops(dim=64)
    values = refuse_pairs(left, right, diagnostics, (kp0, d0[:, :48], "A48"), (kp1, d1, "N64"))
    assert matches == [] and int(values["matched"]) == 0
    left_ok = features_msg(kp0, d0, "N64", sec=1000)
    right_ok = features_msg(kp1, d1, "N64", sec=1000)

    class Both:  # publish_until on the pair
        def publish(self, _):
            left.publish(left_ok)
            right.publish(right_ok)

    publish_until(Both(), None, matches)
    assert len(pointcloud2_to_matches(matches[-1]).confidence) >= 250
    assert node.matcher.settings.method == "mnn"
    assert capfd.readouterr().err.count("descriptor dimensions differ") == 1


def test_matcher_parameters(ros):
    node = matcher(ros)
    name = node.get_name()
    result = ros.set_parameters(name, [Parameter("method", value="hungarian")])
    assert not result.successful and "hungarian" in result.reason
    result = ros.set_parameters(name, [Parameter("temperature", value=0.0)])
    assert not result.successful
    result = ros.set_parameters(name, [Parameter("method", value="mnn"),
                                        Parameter("ratio", value=0.9)])
    assert result.successful and node.matcher.settings.ratio == 0.9
    assert node.matcher.settings.method == "mnn"


def test_integers_are_taken_for_decimal_parameters(ros):
    """`-p temperature:=10` and `ros2 param set ... threshold 1`: rclpy types parameters
    strictly and would refuse an integer for a decimal; the nodes take it as the decimal."""
    node = matcher(ros, Parameter("temperature", value=10), Parameter("method", value="mnn"))
    assert node.get_parameter("temperature").value == 10.0
    assert isinstance(node.get_parameter("temperature").value, float)
    assert node.matcher.settings.temperature == 10.0
    result = ros.set_parameters(node.get_name(), [Parameter("threshold", value=1)])
    assert result.successful, result.reason
    assert node.get_parameter("threshold").value == 1.0 and node.matcher.settings.threshold == 1.0
    # a string stays a type error, with rclpy's reason
    result = ros.set_parameters(node.get_name(), [Parameter("threshold", value="high")])
    assert not result.successful


def test_matcher_threads_parameter_sets_torch_threads(ros):
    """`threads` sets torch's threads for the process at configure (diagnostics report them);
    0 leaves them as they are."""
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        matcher(ros, Parameter("threads", value=0))
        assert torch.get_num_threads() == 2
        diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
        node = matcher(ros, Parameter("threads", value=1))
        assert torch.get_num_threads() == 1
        assert wait_until(lambda: diagnostics_values(diagnostics, "matcher").get(
            "torch_threads") == "1")
        assert node.get_parameter("threads").value == 1
    finally:
        torch.set_num_threads(before)


def test_a_misspelt_parameter_is_named_not_ignored_in_silence(ros, capfd):
    node = extractor(ros, Parameter("max_keypoint", value=512))
    assert node.get_parameter("max_keypoints").value == 1024  # rclpy ignored it
    err = capfd.readouterr().err
    assert "parameter max_keypoint is not one of this node's and is ignored (did you mean " \
           "max_keypoints?)" in err, err


@pytest.mark.parametrize("section", [
    "clidd_extractor", "/clidd_extractor", "robot:\n  clidd_extractor", "/robot/clidd_extractor",
    "/*", "/robot/*", "/**", "/**/clidd_extractor", "/robot/**", "clidd_matcher", "/robot",
    "/*/*"])
def test_which_params_file_sections_apply_is_what_rcl_does(section, tmp_path, ros_domain_id):
    """section_applies (the node's warning about a file that sets it nothing) against rcl
    itself, in the root namespace and in /robot."""
    import yaml

    from clidd_ros.nodes.params import given_params, params_file_sections, section_applies

    path = tmp_path / "params.yaml"
    indent = "  " * (section.count("\n") + 1)
    path.write_text(f"{section}:\n{indent}ros__parameters:\n{indent}  marker: 1\n")
    (name,) = params_file_sections(yaml.safe_load(path.read_text()))
    for namespace in ("/", "/robot"):
        context = rclpy.Context()
        rclpy.init(args=["test", "--ros-args", "--params-file", str(path)], context=context)
        try:
            node = rclpy.create_node("clidd_extractor", namespace=namespace, context=context)
            applied = "marker" in given_params(node)
            assert section_applies(name, node.get_fully_qualified_name()) == applied, \
                (name, namespace)
            node.destroy_node()
        finally:
            rclpy.shutdown(context=context)


@pytest.mark.parametrize("preset", sorted((Path(__file__).parents[1] / "config" / "presets")
                                          .glob("*.yaml")), ids=lambda path: path.stem)
def test_presets_name_only_extractor_parameters(preset):
    import yaml

    from clidd_ros.nodes import extractor_node

    values = yaml.safe_load(preset.read_text())["/**"]["ros__parameters"]
    assert set(values) <= {p.name for p in extractor_node.PARAMS}


@pytest.mark.parametrize("name", ["extractor", "matcher"])
def test_config_files_hold_every_default(name):
    import yaml

    from clidd_ros.nodes import extractor_node, matcher_node

    params = (extractor_node if name == "extractor" else matcher_node).PARAMS
    config = yaml.safe_load((Path(__file__).parents[1] / "config" / f"{name}.yaml").read_text())
    values = config["/**"]["ros__parameters"]
    assert values == {p.name: p.default for p in params}
