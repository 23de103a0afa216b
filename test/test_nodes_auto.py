"""`variant: auto` in the extractor node: real rclpy and DDS, fake variant timings.

The node gets :func:`clidd_ros.variant_select.select_variant` with a fake clock and fake
per-variant latencies (``make_node(select=...)``): A48 10 ms, N64 20 ms, ... U128 90 ms.
"""
from __future__ import annotations

import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import Image, PointCloud2  # noqa: E402
from test_nodes import (  # noqa: E402
    RANDOM_CPU,
    TIMEOUT,
    diagnostics_values,
    image_msg,
    publish_until,
    publish_until_answered,
    scene,
    wait_for_diagnostics,
)
from test_variant_select import NO_MANIFEST, FakeMachine, linear_latencies  # noqa: E402

from clidd_ros.model.config import VARIANTS  # noqa: E402
from clidd_ros.nodes.body import StartupError  # noqa: E402
from clidd_ros.variant_select import select_variant  # noqa: E402
from msg_adapters import pointcloud2_to_features  # noqa: E402

PRESETS = Path(__file__).resolve().parents[1] / "config" / "presets"


class FakeSelect:
    """select_variant over a FakeMachine (10 ms per variant step, no cache); records calls."""

    def __init__(self):
        self.calls: list[dict] = []

    def __call__(self, **kwargs):
        self.calls.append(kwargs)
        machine = FakeMachine(linear_latencies())
        return select_variant(**kwargs, make_runner=machine.make_runner, clock=machine.clock,
                              key="fake-machine", manifest=NO_MANIFEST, use_cache=False)


def auto_extractor(ros, select, *overrides: Parameter, cli_args=None):
    from clidd_ros.nodes.extractor_node import make_node

    return ros.add(make_node(ros.context, select=select, cli_args=cli_args,
                             parameter_overrides=[*RANDOM_CPU, *overrides]))


def image_io(ros):
    """(image publisher, received features) once both are matched."""
    features = ros.collect(PointCloud2, "features")
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    return pub, features


def first_features(ros, msg=None):
    """Publish an image until features come back: (publisher, received, first decoded)."""
    pub, features = image_io(ros)
    publish_until(pub, msg or image_msg(scene(), "mono8"), features)
    return pub, features, pointcloud2_to_features(features[-1])


def newest_status(diagnostics: list, task: str):
    return next(status for array in reversed(diagnostics) for status in array.status
                if status.name.endswith(f": {task}"))


def test_budget_between_two_variants_picks_the_slower_one_within_it(ros):
    select = FakeSelect()
    # L64 takes 60 ms, G128 70 ms; the budget wins over the (impossible) target_fps.
    node = auto_extractor(ros, select, Parameter("variant", value="auto"),
                          Parameter("target_fps", value=1000.0),
                          Parameter("latency_budget_ms", value=65.0),
                          Parameter("max_keypoints", value=300),
                          Parameter("diagnostics_period", value=0.2))
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    assert node.get_parameter("variant_selected").value == ""
    assert select.calls == []  # nothing is timed before an image arrives
    values = wait_for_diagnostics(diagnostics, "extractor", lambda v: "auto_variant" in v)
    assert values["auto_variant"].startswith("pending") and values["variant"] == "A48"

    tiny = image_msg(scene(8, 8), "mono8")  # malformed: must not be what the choice is timed at
    pub, features = image_io(ros)
    deadline = time.monotonic() + TIMEOUT
    while int(diagnostics_values(diagnostics, "extractor").get("malformed", 0)) == 0:
        assert time.monotonic() < deadline, "the tiny image was never counted as malformed"
        pub.publish(tiny)
        time.sleep(0.3)
    assert select.calls == []

    decoded = pointcloud2_to_features(publish_until_answered(
        pub, image_msg(scene(120, 160), "mono8", sec=2), features))
    assert decoded.variant == "L64" and decoded.descriptors.shape[1] == 64
    assert 0 < len(decoded.keypoints) <= 300
    assert node.get_parameter("variant_selected").value == "L64"
    assert len(select.calls) == 1, "selection runs once, not per frame"
    call = select.calls[0]
    assert call["image_size"] == (120, 160) and call["latency_budget_ms"] == 65.0
    assert (call["device"], call["backend"], call["max_keypoints"]) == ("cpu", "torch", 300)
    assert call["candidates"] == list(VARIANTS)  # random weights: every variant can load

    values = wait_for_diagnostics(diagnostics, "extractor",
                                  lambda v: v.get("auto_variant") == "L64")
    assert values["auto_budget_met"] == "True" and float(values["auto_budget_ms"]) == 65.0
    assert "chose L64" in values["auto_reason"] and values["variant"] == "L64"
    assert values["descriptor_dim"] == "64"

    answer = publish_until_answered(pub, image_msg(scene(120, 160), "mono8", sec=3), features)
    assert pointcloud2_to_features(answer).variant == "L64"
    assert len(select.calls) == 1


def test_impossible_budget_takes_the_fastest_and_says_so(ros, capfd):
    select = FakeSelect()
    node = auto_extractor(ros, select, Parameter("variant", value="auto"),
                          Parameter("latency_budget_ms", value=5.0),
                          Parameter("diagnostics_period", value=0.2))
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    _, _, decoded = first_features(ros)
    assert decoded.variant == "A48" and decoded.descriptors.shape[1] == 48
    assert node.get_parameter("variant_selected").value == "A48"
    values = wait_for_diagnostics(diagnostics, "extractor",
                                  lambda v: v.get("auto_variant") == "A48")
    assert values["auto_budget_met"] == "False" and "NOT met" in values["auto_reason"]
    status = newest_status(diagnostics, "extractor")
    assert status.level == bytes([1]) and "NOT met" in status.message
    log = capfd.readouterr().err
    assert "[WARN]" in log and "<- chosen" in log and "budget NOT met" in log


def test_switching_to_and_from_auto_at_run_time(ros):
    select = FakeSelect()
    node = auto_extractor(ros, select)
    name = node.get_name()
    pub, features, decoded = first_features(ros)
    assert decoded.variant == "A48" and select.calls == []

    result = ros.set_parameters(name, [Parameter("variant", value="auto")])
    assert not result.successful and "target_fps" in result.reason, result.reason
    result = ros.set_parameters(name, [Parameter("variant", value="auto"),
                                       Parameter("target_fps", value=40.0)])  # 25 ms
    assert result.successful, result.reason
    assert node.get_parameter("variant_selected").value == ""
    decoded = pointcloud2_to_features(publish_until_answered(
        pub, image_msg(scene(), "mono8", sec=2), features))
    assert decoded.variant == "N64" and decoded.descriptors.shape[1] == 64
    assert node.get_parameter("variant_selected").value == "N64"
    assert select.calls[-1]["target_fps"] == 40.0

    result = ros.set_parameters(name, [Parameter("variant_selected", value="U128")])
    assert not result.successful and "read-only" in result.reason, result.reason
    # Another extractor setting while auto: the choice depends on it, so it is made again.
    result = ros.set_parameters(name, [Parameter("max_keypoints", value=200)])
    assert result.successful and node.get_parameter("variant_selected").value == ""
    answer = publish_until_answered(pub, image_msg(scene(), "mono8", sec=3), features)
    assert pointcloud2_to_features(answer).variant == "N64"
    assert len(select.calls) == 2 and select.calls[-1]["max_keypoints"] == 200

    result = ros.set_parameters(name, [Parameter("variant", value="T64")])
    assert result.successful, result.reason
    assert node.get_parameter("variant_selected").value == ""
    answer = publish_until_answered(pub, image_msg(scene(), "mono8", sec=4), features)
    assert pointcloud2_to_features(answer).variant == "T64"
    assert len(select.calls) == 2


def test_auto_without_a_budget_does_not_start(ros):
    with pytest.raises(StartupError, match="target_fps"):
        auto_extractor(ros, FakeSelect(), Parameter("variant", value="auto"))


def test_preset_params_file_runs_auto(ros):
    select = FakeSelect()
    node = auto_extractor(ros, select, cli_args=[
        "--ros-args", "--params-file", str(PRESETS / "embedded_fast.yaml")])
    assert node.get_parameter("variant").value == "auto"
    _, _, decoded = first_features(ros)
    # 30 FPS = 33.3 ms: T64 (30 ms) is the slowest variant within it.
    assert decoded.variant == "T64" and 0 < len(decoded.keypoints) <= 512
    assert decoded.descriptors.shape[1] == 64 and decoded.descriptor_encoding == "int8"
    assert select.calls[0]["max_image_size"] == 640


def test_warmup_size_chooses_at_start_up_before_any_image(ros, capfd):
    select = FakeSelect()
    node = auto_extractor(ros, select, Parameter("variant", value="auto"),
                          Parameter("latency_budget_ms", value=65.0),
                          Parameter("warmup_size", value=[160, 120]))
    # Chosen while the node was made, at the camera's size, and reported before any image.
    assert len(select.calls) == 1 and select.calls[0]["image_size"] == (120, 160)
    assert node.get_parameter("variant_selected").value == "L64"
    log = capfd.readouterr().err
    assert log.index("warming up at 160x120") < log.index("variant auto: timing 9 variants")
    assert log.index("<- chosen") < log.index("ready: L64, backend torch, warmed up at 160x120")
    _, _, decoded = first_features(ros, image_msg(scene(120, 160), "mono8"))
    assert decoded.variant == "L64" and len(select.calls) == 1  # the first frame is L64


@pytest.mark.parametrize("size,words", [([320], "expected [WIDTH, HEIGHT]"),
                                        ([320, -1], "expected [WIDTH, HEIGHT]"),
                                        ([8, 8], "8x8")])
def test_warmup_size_that_cannot_work_does_not_start(ros, size, words):
    with pytest.raises(StartupError, match=words.replace("[", r"\[")):
        auto_extractor(ros, FakeSelect(), Parameter("warmup_size", value=size))
