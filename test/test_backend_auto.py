"""``backend: auto`` on the CPU: the fastest of torch and the installed engines, per size."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

import clidd_ros.engines.auto as auto
from clidd_ros.engines import installed_engines
from clidd_ros.engines.cache import CACHE_ENV as ENGINE_CACHE_ENV
from clidd_ros.extractor import Extractor
from clidd_ros.pipeline import ExtractorSettings, FeaturePipeline
from clidd_ros.render import procedural_texture
from msg_adapters import numpy_to_image

INSTALLED = installed_engines()
needs_engines = pytest.mark.skipif(not INSTALLED, reason="no engine installed (pip install "
                                   ".[engines]); the dev requirements install both")
SIZE = (96, 128)


@pytest.fixture(autouse=True)
def unpinned(monkeypatch, tmp_path):
    """auto unpinned (conftest pins torch for the rest of the suite), private caches."""
    monkeypatch.delenv(auto.PIN_ENV, raising=False)
    monkeypatch.setenv(auto.CACHE_ENV, str(tmp_path / "backend_timings.json"))
    monkeypatch.setenv(ENGINE_CACHE_ENV, str(tmp_path / "engines"))
    return tmp_path


def _image(size=SIZE) -> np.ndarray:
    return procedural_texture(*size, seed=3)


def rows(**p50):
    return [auto.BackendTiming(name, ms, ms * 1.1, 10) for name, ms in p50.items()]


def test_choose_takes_the_fastest_median_and_keeps_torch_on_a_tie():
    assert auto.choose(rows(torch=10.0, onnxruntime=8.0, openvino=7.0))[0] == "openvino"
    assert auto.choose(rows(torch=10.0, onnxruntime=12.0))[0] == "torch"
    # 1 % faster is within the tie margin: the reference stays.
    backend, reason = auto.choose(rows(torch=10.0, openvino=9.9))
    assert backend == "torch" and "openvino 9.90" in reason
    assert auto.choose(rows(torch=10.0, openvino=9.7))[0] == "openvino"


def test_timing_is_interleaved_warmed_up_and_bounded():
    calls, now = [], [0.0]

    def make(name, cost):
        def call():
            calls.append(name)
            now[0] += cost
        return call

    table = auto.time_interleaved({"torch": make("torch", 1.0), "openvino": make("openvino", 0.5)},
                                  rounds=10, min_rounds=3, time_limit_s=2.0,
                                  clock=lambda: now[0])
    # warm-ups, then rounds of both until the 2 s limit passed (after the minimum 3 rounds)
    assert calls[:2] == ["torch", "openvino"]
    assert calls[2:] == ["torch", "openvino"] * 3
    assert [(r.backend, r.runs, r.p50_ms) for r in table] == [("torch", 3, 1000.0),
                                                             ("openvino", 3, 500.0)]


def test_pin_and_missing_engines_need_no_timing(monkeypatch, caplog):
    def never(name):
        raise AssertionError(f"timed {name}")

    monkeypatch.setenv(auto.PIN_ENV, "openvino")
    decision = auto.decide(SIZE, "key", never)
    assert decision.backend == "openvino" and "pinned" in decision.reason
    monkeypatch.setenv(auto.PIN_ENV, "tensorrt")
    with pytest.raises(ValueError, match="CLIDD_CPU_BACKEND must be torch"):
        auto.decide(SIZE, "key", never)
    monkeypatch.delenv(auto.PIN_ENV)
    monkeypatch.setattr(auto, "installed_engines", lambda: ())
    with caplog.at_level(logging.WARNING, logger="clidd_ros.backend"):
        decision = auto.decide(SIZE, "key", never)
    assert decision.backend == "torch" and decision.table == []
    assert "pip install .[engines]" in caplog.text


def test_timings_are_cached_per_key_and_a_damaged_entry_is_timed_again(monkeypatch, tmp_path):
    monkeypatch.setattr(auto, "installed_engines", lambda: ("onnxruntime",))
    timed = []
    clock = iter(range(10_000)).__next__

    def make(name):
        cost = {"torch": 3, "onnxruntime": 1}[name]

        def call():
            timed.append(name)
            for _ in range(cost - 1):
                clock()
        return call

    first = auto.decide(SIZE, "k1", make, clock=clock)
    assert first.backend == "onnxruntime" and not any(r.cached for r in first.table)
    count = len(timed)
    again = auto.decide(SIZE, "k1", make)
    assert len(timed) == count and again.backend == "onnxruntime"
    assert all(r.cached for r in again.table)
    auto.decide(SIZE, "k2", make)  # another key (size, settings, machine) is timed
    assert len(timed) > count
    path = tmp_path / "backend_timings.json"
    data = json.loads(path.read_text())
    data["entries"]["k1"]["torch"]["p50_ms"] = "fast"
    path.write_text(json.dumps(data))
    count = len(timed)
    assert auto.decide(SIZE, "k1", make).backend == "onnxruntime"
    assert len(timed) > count


@needs_engines
def test_extractor_times_every_installed_backend_on_the_first_frame_of_a_size():
    torch.manual_seed(0)
    extractor = Extractor("A48", weights="random", device="cpu")
    assert extractor.backend_auto and extractor.backend == "torch"
    extractor.warm_up()  # a blank 64 px frame chooses nothing
    assert extractor.backend_decisions == {}
    image = _image()
    features = extractor(image)
    decision = extractor.backend_decisions[SIZE]
    assert [row.backend for row in decision.table] == ["torch", *INSTALLED]
    assert all(row.runs >= auto.MIN_ROUNDS and row.p50_ms > 0 for row in decision.table)
    assert extractor.backend == decision.backend == auto.choose(decision.table)[0]
    # whichever won, the features are the reference's (engines are equal to torch)
    torch.manual_seed(0)
    expected = Extractor("A48", weights="random", device="cpu", backend="torch")(image)
    assert len(expected) > 50
    shared = (np.abs(features.keypoints[:, None] - expected.keypoints[None]).max(2) < 1e-3)
    assert shared.any(1).mean() >= 0.99
    # a second frame of the size is not timed again; a new size is
    extractor(image)
    assert list(extractor.backend_decisions) == [SIZE]
    extractor(_image((64, 96)))
    assert list(extractor.backend_decisions) == [SIZE, (64, 96)]


@needs_engines
def test_a_restart_reads_the_cached_choice_and_the_batch_path_chooses_too():
    first = Extractor("A48", weights="random", device="cpu")
    first(_image())
    restarted = Extractor("A48", weights="random", device="cpu")
    restarted(_image())
    table = restarted.backend_decisions[SIZE].table
    assert table and all(row.cached for row in table)
    batch = torch.from_numpy(_image()).permute(2, 0, 1).float().div(255).expand(2, 3, *SIZE)
    out = Extractor("A48", weights="random", device="cpu").extract_tensor(batch)
    assert len(out) == 2
    other = Extractor("A48", weights="random", device="cpu")
    other.extract_tensor(batch)
    assert SIZE in other.backend_decisions


@needs_engines
def test_the_pipeline_reports_the_choice_with_the_frame_that_made_it():
    pipeline = FeaturePipeline(ExtractorSettings(weights="random", device="cpu"))
    assert pipeline.extractor.backend_decisions == {}  # the warm-up chose nothing
    msg = numpy_to_image(_image(), "rgb8")
    first = pipeline.process(msg)
    assert first.backend_decision is not None
    assert first.backend_decision.backend == pipeline.extractor.backend
    assert "backend auto at 128x96" in "\n".join(first.backend_decision.table_lines())
    assert pipeline.process(msg).backend_decision is None


@needs_engines
def test_the_node_reports_the_choice_in_diagnostics(ros_domain_id):
    pytest.importorskip("rclpy")
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, PointCloud2
    from test_nodes import Ros, image_msg, publish_until, wait_for_diagnostics

    from clidd_ros.nodes.extractor_node import make_node

    ros = Ros(ros_domain_id)
    try:
        node = ros.add(make_node(ros.context, parameter_overrides=[
            Parameter("weights", value="random"), Parameter("device", value="cpu"),
            Parameter("diagnostics_period", value=0.2)]))
        diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
        features = ros.collect(PointCloud2, "features")
        pub = ros.publisher(Image, "image", qos_profile_sensor_data)
        ros.wait_for_publisher("features")
        publish_until(pub, image_msg(_image(), "rgb8"), features)
        values = wait_for_diagnostics(diagnostics, "extractor",
                                      lambda v: "backend_auto" in v)
        chosen = node.pipeline.extractor.backend_decisions[SIZE].backend
        assert values["backend"] == chosen
        assert values["backend_auto"].startswith(f"128x96: chose {chosen}")
    finally:
        ros.close()
