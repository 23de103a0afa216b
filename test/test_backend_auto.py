"""``backend: auto`` on the CPU: the fastest of torch and the installed engines, per size."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

import clidd_ros.engines.auto as auto
from clidd_ros.backends import EngineUnavailable, installed_engines
from clidd_ros.engines.cache import CACHE_ENV as ENGINE_CACHE_ENV
from clidd_ros.extractor import Extractor
from clidd_ros.pipeline import ExtractorSettings, FeaturePipeline
from clidd_ros.render import procedural_texture
from msg_adapters import numpy_to_image

INSTALLED = installed_engines()
needs_engines = pytest.mark.skipif(not INSTALLED, reason="no engine installed (pip install "
                                   ".[engines]); the dev requirements install both")
SIZE = (96, 128)
RGB8 = "uint8x3"  # the input kind of _image(): uint8 RGB at the network size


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
    monkeypatch.setattr(auto, "engine_installed", lambda name: True)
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


def test_a_pinned_engine_that_is_not_installed_fails_once_at_start(monkeypatch):
    monkeypatch.setattr(auto, "engine_installed", lambda name: False)
    monkeypatch.setenv(auto.PIN_ENV, "openvino")
    with pytest.raises(EngineUnavailable, match=r"^\$CLIDD_CPU_BACKEND=openvino pins backend "
                       r"auto to openvino, which is not installed: pip install \.\[engines\]"):
        Extractor("A48", weights="random", device="cpu")
    monkeypatch.setenv(auto.PIN_ENV, "tensorrt")
    with pytest.raises(ValueError, match="CLIDD_CPU_BACKEND must be torch"):
        Extractor("A48", weights="random", device="cpu")
    monkeypatch.setenv(auto.PIN_ENV, "torch")  # the reference needs no engine
    assert Extractor("A48", weights="random", device="cpu")(_image()).descriptors.shape[1] == 48


def test_a_failing_engine_is_dropped_and_its_failure_cached(monkeypatch, tmp_path, caplog):
    """decide() with an engine that raises on its warm-up and one that raises on its third
    call: both dropped with one warning each, the choice made among the rest and cached with
    the failures, so that a restart neither tries them again nor times the rest."""
    monkeypatch.setattr(auto, "installed_engines", lambda: ("onnxruntime", "openvino"))
    calls = {"torch": 0, "onnxruntime": 0, "openvino": 0}

    def make(name):
        def call():
            calls[name] += 1
            if name == "openvino":
                raise RuntimeError("compile failed\n(a long engine message)")
            if name == "onnxruntime" and calls[name] == 3:
                raise OSError("disk full")
        return call

    with caplog.at_level(logging.WARNING, logger="clidd_ros.backend"):
        decision = auto.decide(SIZE, "k", make, input_kind="uint8")
    assert decision.backend == "torch" and decision.input_kind == "uint8"
    assert calls["openvino"] == 1 and calls["onnxruntime"] == 3 and calls["torch"] > 3
    assert [(row.backend, row.error) for row in decision.table] == [
        ("torch", ""), ("onnxruntime", "OSError: disk full"),
        ("openvino", "RuntimeError: compile failed")]
    assert "dropped onnxruntime, openvino (failed)" in decision.reason
    assert "dropped: RuntimeError: compile failed" in "\n".join(decision.table_lines())
    assert [r.getMessage() for r in caplog.records] == [
        "backend auto: openvino dropped, it failed: RuntimeError: compile failed",
        "backend auto: onnxruntime dropped, it failed: OSError: disk full"]
    calls.update(torch=0, onnxruntime=0, openvino=0)
    restarted = auto.decide(SIZE, "k", make, input_kind="uint8")
    assert calls == {"torch": 0, "onnxruntime": 0, "openvino": 0}
    assert restarted.backend == "torch" and all(row.cached for row in restarted.table)
    assert [row.error for row in restarted.table] == [row.error for row in decision.table]


def test_torch_failing_is_the_frames_failure(monkeypatch):
    monkeypatch.setattr(auto, "installed_engines", lambda: ("openvino",))

    def make(name):
        def call():
            if name == "torch":
                raise ValueError("a bad frame")
        return call

    with pytest.raises(ValueError, match="a bad frame"):
        auto.decide(SIZE, "k", make)


@pytest.mark.skipif("openvino" not in INSTALLED, reason="needs openvino (pip install "
                    ".[engines]; the dev requirements install it)")
def test_an_engine_that_cannot_open_its_graphs_is_dropped_and_frames_go_on(monkeypatch, caplog):
    from clidd_ros.engines.runners import OpenVinoRunner

    opened = []

    def cannot_open(runner, path):
        opened.append(path)
        raise RuntimeError(f"cannot compile {path.name} (simulated)")

    monkeypatch.setattr(OpenVinoRunner, "_open", cannot_open)
    extractor = Extractor("A48", weights="random", device="cpu")
    image = _image()
    with caplog.at_level(logging.WARNING, logger="clidd_ros.backend"):
        frames = [extractor(image) for _ in range(3)]  # frames 0, 1, 2
    assert all(len(features) > 0 for features in frames)
    assert len(opened) == 1
    assert ["openvino dropped" in r.getMessage() for r in caplog.records].count(True) == 1
    decision = extractor.backend_decisions[(*SIZE, RGB8)]
    assert list(extractor.backend_decisions) == [(*SIZE, RGB8)]
    assert decision.backend != "openvino" and extractor.backend == decision.backend
    assert "openvino" not in extractor._engines
    errors = {row.backend: row.error for row in decision.table}
    assert errors["openvino"].startswith("RuntimeError: cannot compile")
    # cached: a restart chooses without trying openvino again
    restarted = Extractor("A48", weights="random", device="cpu")
    restarted(image)
    assert len(opened) == 1 and restarted.backend == decision.backend


@needs_engines
def test_engines_not_chosen_are_closed(monkeypatch):
    """Timing opens every candidate's graphs; those not chosen for a size are closed, and an
    engine chosen for no size is dropped."""
    engine = INSTALLED[0]
    choice = {"backend": "torch"}
    monkeypatch.setattr(auto, "choose", lambda table: (choice["backend"], "forced"))
    extractor = Extractor("A48", weights="random", device="cpu")
    extractor(_image())
    assert extractor.backend == "torch" and extractor._engines == {}
    choice["backend"] = engine
    extractor(_image((64, 96)))
    assert list(extractor._engines) == [engine] and extractor.backend == engine
    assert extractor._engines[engine].open_sizes == [(64, 96)]
    choice["backend"] = "torch"
    extractor(_image((128, 160)))  # timed there too, but not chosen: closed again
    assert extractor._engines[engine].open_sizes == [(64, 96)]
    extractor(_image((64, 96)))  # the chosen one still runs its size
    assert extractor.backend == engine


@needs_engines
def test_each_input_kind_of_a_size_is_decided_apart():
    """RGB and gray frames of one size go into different engine graphs: each kind has its own
    decision, keyed like its timings."""
    extractor = Extractor("A48", weights="random", device="cpu")
    rgb = _image()
    extractor(rgb)
    extractor(rgb[..., 1].copy())
    extractor(rgb[..., 1].astype(np.float32) / 255)
    assert list(extractor.backend_decisions) == [(*SIZE, RGB8), (*SIZE, "uint8"),
                                                 (*SIZE, "float32")]
    for (_, _, kind), decision in extractor.backend_decisions.items():
        assert decision.input_kind == kind and f"/{kind}/" in decision.key
        assert decision.label == f"128x96 {kind}"


@needs_engines
def test_extractor_times_every_installed_backend_on_the_first_frame_of_a_size():
    torch.manual_seed(0)
    extractor = Extractor("A48", weights="random", device="cpu")
    assert extractor.backend_auto and extractor.backend == "torch"
    extractor.warm_up()  # a blank 64 px frame chooses nothing
    assert extractor.backend_decisions == {}
    image = _image()
    features = extractor(image)
    decision = extractor.backend_decisions[(*SIZE, RGB8)]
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
    assert list(extractor.backend_decisions) == [(*SIZE, RGB8)]
    extractor(_image((64, 96)))
    assert list(extractor.backend_decisions) == [(*SIZE, RGB8), (64, 96, RGB8)]


@needs_engines
def test_a_restart_reads_the_cached_choice_and_the_batch_path_chooses_too():
    first = Extractor("A48", weights="random", device="cpu")
    first(_image())
    restarted = Extractor("A48", weights="random", device="cpu")
    restarted(_image())
    table = restarted.backend_decisions[(*SIZE, RGB8)].table
    assert table and all(row.cached for row in table)
    batch = torch.from_numpy(_image()).permute(2, 0, 1).float().div(255).expand(2, 3, *SIZE)
    out = Extractor("A48", weights="random", device="cpu").extract_tensor(batch)
    assert len(out) == 2
    other = Extractor("A48", weights="random", device="cpu")
    other.extract_tensor(batch)
    assert (*SIZE, "tensor2") in other.backend_decisions


@needs_engines
def test_the_pipeline_reports_the_choice_with_the_frame_that_made_it():
    pipeline = FeaturePipeline(ExtractorSettings(weights="random", device="cpu"))
    assert pipeline.extractor.backend_decisions == {}  # the warm-up chose nothing
    msg = numpy_to_image(_image(), "rgb8")
    first = pipeline.process(msg)
    assert first.backend_decision is not None
    assert first.backend_decision.backend == pipeline.extractor.backend
    assert "backend auto at 128x96 uint8x3" in "\n".join(first.backend_decision.table_lines())
    assert pipeline.process(msg).backend_decision is None


@needs_engines
def test_the_choice_is_the_current_backend_before_it_is_recorded(monkeypatch):
    """/diagnostics reads the decisions and ``backend`` from another thread: a decision once
    visible must never sit beside the last candidate timed."""
    extractor = Extractor("A48", weights="random", device="cpu")
    seen = []

    class Watched(dict):
        def __setitem__(self, key, decision):
            seen.append((extractor.backend, decision.backend))
            super().__setitem__(key, decision)

    extractor.backend_decisions = Watched()
    # torch is timed first: chosen, it is not the backend the timing left current
    monkeypatch.setattr(auto, "choose", lambda table: ("torch", "chosen by the test"))
    extractor(_image())
    assert seen == [("torch", "torch")]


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
        chosen = node.pipeline.extractor.backend_decisions[(*SIZE, RGB8)].backend
        assert values["backend"] == chosen
        assert values["backend_auto"].startswith(f"128x96 uint8x3: chose {chosen}")
    finally:
        ros.close()
