"""clidd_ros.pipeline without ROS: settings, frames, atomic swaps, matching, synchronisation."""
from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from clidd_ros.bagio.messages import TYPES
from clidd_ros.model.weights import WeightsError
from clidd_ros.pipeline import (
    ApproximateSync,
    ExtractorSettings,
    FeaturePipeline,
    FrameMatcher,
    Incompatible,
    MalformedInput,
    MatchResult,
    MatchSettings,
    SequentialPairs,
    decode_features,
    draw_keypoints,
    draw_matches,
)
from clidd_ros.variant_select import Decision
from msg_adapters import features_to_pointcloud2, numpy_to_image, pointcloud2_to_matches

IMAGE = TYPES["sensor_msgs/msg/Image"]  # rosbags classes, as `clidd-bag process` uses
COMPRESSED = TYPES["sensor_msgs/msg/CompressedImage"]
CLOUD = TYPES["sensor_msgs/msg/PointCloud2"]
RANDOM = ExtractorSettings(weights="random", device="cpu", max_keypoints=128)


def scene(height: int = 120, width: int = 160, seed: int = 0) -> np.ndarray:
    """A textured gray image (blobs and edges) so that detection finds structure."""
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.random((height, width)).astype(np.float32), (0, 0), 2.0)
    image = (image - image.min()) / (np.ptp(image) + 1e-6)
    return (image * 255).astype(np.uint8)


def shifted_crops(shift=(7.0, -4.0), count: int = 300, dim: int = 48, seed: int = 1):
    """Two views of one synthetic scene: frame 1 is frame 0's crop moved by ``shift``.

    Every scene point has a distinctive random unit descriptor (random-init networks give
    near-identical descriptors, useless for this check); frame 1 sees the points at
    p - shift, plus descriptor noise, in a shuffled order, plus points only it sees.
    """
    rng = np.random.default_rng(seed)
    points = rng.uniform(20, 300, (count, 2)).astype(np.float32)
    descriptors = rng.normal(size=(count, dim)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    order = rng.permutation(count)
    noisy = descriptors[order] + 0.05 * rng.normal(size=(count, dim)).astype(np.float32)
    extra = rng.normal(size=(50, dim)).astype(np.float32)
    desc1 = np.concatenate([noisy, extra])
    desc1 /= np.linalg.norm(desc1, axis=1, keepdims=True)
    kp1 = np.concatenate([points[order] - np.float32(shift),
                          rng.uniform(20, 300, (50, 2)).astype(np.float32)])
    return (points, descriptors), (kp1, desc1.astype(np.float32))


@pytest.fixture(scope="module")
def pipeline():
    return FeaturePipeline(RANDOM, features_cls=CLOUD)


def rosbags_image(array, encoding, sec=4):
    msg = numpy_to_image(array, encoding, msg_cls=IMAGE)
    msg.header.stamp.sec, msg.header.frame_id = sec, "cam"
    return msg


def test_pipeline_module_never_imports_rclpy():
    code = "import sys, clidd_ros.pipeline; sys.exit('rclpy' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


@pytest.mark.parametrize("change,words", [
    ({"variant": "B12"}, "B12"), ({"device": "tpu"}, "tpu"), ({"backend": "cuda"}, "backend"),
    ({"max_keypoints": 0}, "max_keypoints"), ({"nms_radius": -1}, "nms_radius"),
    ({"score_threshold": float("nan")}, "score_threshold"),
    ({"max_image_size": 20}, "max_image_size"),
    ({"variant": "auto"}, "target_fps > 0 or latency_budget_ms > 0"),
    ({"variant": "auto", "target_fps": 15.0, "weights": "a48.pt"}, "weights file"),
    ({"latency_budget_ms": float("nan")}, "latency_budget_ms"),
])
def test_settings_problems(change, words):
    settings = RANDOM.updated(change)
    assert words in settings.problem()
    with pytest.raises(ValueError, match=words):
        settings.build()


def test_settings_conventions_map_to_extractor_arguments():
    extractor = RANDOM.updated({"score_threshold": 0.5, "max_image_size": 64}).build()
    assert extractor.score_threshold == 0.5 and extractor.max_image_size == 64
    default = RANDOM.build()
    assert default.score_threshold is None and default.max_image_size is None
    assert ExtractorSettings.from_mapping({"variant": "N64", "qos_depth": 3}).variant == "N64"


@pytest.mark.parametrize("encoding", ["mono8", "mono16", "bgr8", "rgb8", "jpeg"])
def test_frames_of_every_encoding(pipeline, encoding):
    gray = scene()
    if encoding == "jpeg":
        msg = COMPRESSED(header=rosbags_image(gray, "mono8").header, format="jpeg",
                         data=np.frombuffer(cv2.imencode(".jpg", gray)[1], np.uint8))
    else:
        array = {"mono8": gray, "mono16": gray.astype(np.uint16) * 257,
                 "bgr8": np.dstack([gray] * 3), "rgb8": np.dstack([gray] * 3)}[encoding]
        msg = rosbags_image(array, encoding)
    result = pipeline.process(msg)
    assert 0 < len(result.features) <= 128
    assert type(result.message) is CLOUD  # built with the class the caller chose
    decoded = decode_features(result.message)
    assert decoded.stamp == (4, 0) and decoded.frame_id == "cam" and decoded.variant == "A48"
    np.testing.assert_array_equal(decoded.keypoints, result.features.keypoints)


def test_malformed_frames(pipeline):
    short = rosbags_image(scene(), "mono8")
    short.data = short.data[:10]
    with pytest.raises(MalformedInput, match="data"):
        pipeline.process(short)
    with pytest.raises(MalformedInput, match="at least"):
        pipeline.process(rosbags_image(scene(16, 16), "mono8"))
    with pytest.raises(MalformedInput):
        pipeline.process(object())


def test_int8_descriptor_encoding(pipeline):
    pipeline.set_descriptor_encoding("int8")
    try:
        decoded = decode_features(pipeline.process(rosbags_image(scene(), "mono8")).message)
    finally:
        pipeline.set_descriptor_encoding("float32")
    assert decoded.descriptor_encoding == "int8"
    np.testing.assert_allclose(np.linalg.norm(decoded.descriptors, axis=1), 1.0, atol=0.05)
    with pytest.raises(ValueError):
        pipeline.set_descriptor_encoding("bf16")


def test_swap_is_atomic_and_failed_swaps_change_nothing(tmp_path):
    pipeline = FeaturePipeline(RANDOM)
    before = pipeline.extractor
    truncated = tmp_path / "truncated.pt"
    torch.save({"w": torch.zeros(1000)}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:100])
    for settings, error in [(RANDOM.updated({"weights": str(truncated)}), WeightsError),
                            (RANDOM.updated({"weights": str(tmp_path / "no.pt")}), WeightsError),
                            (RANDOM.updated({"variant": "nope"}), ValueError)]:
        with pytest.raises(error):
            pipeline.swap(settings)
        assert pipeline.extractor is before and pipeline.settings == RANDOM
    swapped = pipeline.swap(RANDOM.updated({"variant": "N64"}))
    assert pipeline.extractor is swapped and swapped.descriptor_dim == 64


def test_auto_swap_while_timing_keeps_the_newer_settings():
    """A parameter change during the (blocking) selection wins over the selection's result."""
    auto = RANDOM.updated({"variant": "auto", "latency_budget_ms": 30.0})
    newer = RANDOM.updated({"variant": "T64"})

    def select(**_):
        pipeline.swap(newer)
        return Decision("N64", 30.0, True, "fake", [], [], "paper", "fake", 0.0)

    pipeline = FeaturePipeline(auto, select=select, features_cls=CLOUD)
    assert pipeline.extractor.variant == "A48" and pipeline.decision is None
    result = pipeline.process(rosbags_image(scene(), "mono8"))
    assert result.variant == "T64" and result.decision is None
    assert pipeline.settings == newer and pipeline.decision is None


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_gpu_is_refused():
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        RANDOM.updated({"device": "cuda"}).build()
    assert RANDOM.updated({"device": "auto"}).build().device.type == "cpu"


def cloud(keypoints, descriptors, variant, sec):
    msg = features_to_pointcloud2(keypoints, np.zeros(len(keypoints), np.float32), descriptors,
                                  None, variant, msg_cls=CLOUD)
    msg.header.stamp.sec = sec
    return decode_features(msg)


@pytest.mark.parametrize("method", ["dual_softmax", "mnn"])
def test_shifted_crop_matches_follow_the_shift(method):
    (kp0, d0), (kp1, d1) = shifted_crops(shift=(-12.0, 5.0))
    matcher = FrameMatcher(MatchSettings(method=method), matches_cls=CLOUD)
    result = matcher.match(cloud(kp0, d0, "A48", 1), cloud(kp1, d1, "A48", 2))
    assert isinstance(result, MatchResult) and len(result.idx0) >= 280
    np.testing.assert_allclose(kp0[result.idx0] - kp1[result.idx1], [[-12.0, 5.0]] * len(
        result.idx0), atol=1e-4)
    decoded = pointcloud2_to_matches(result.message)
    assert decoded.stamp0 == (1, 0) and decoded.stamp1 == (2, 0)


def test_incompatible_frames_warn_once_per_change():
    (kp0, d0), (kp1, d1) = shifted_crops(dim=64)
    a48 = cloud(kp0, d0[:, :48], "A48", 1)
    n64, t64 = cloud(kp1, d1, "N64", 2), cloud(kp1, d1, "T64", 3)
    matcher = FrameMatcher(MatchSettings())
    results = [matcher.match(a48, n64) for _ in range(3)]
    assert all(isinstance(r, Incompatible) for r in results)
    assert [r.warn for r in results] == [True, False, False]
    assert "48" in results[0].reason and "64" in results[0].reason
    different_variant = matcher.match(n64, t64)  # same dimension, other network
    assert isinstance(different_variant, Incompatible) and different_variant.warn
    assert isinstance(matcher.match(n64, n64), MatchResult)
    assert matcher.match(a48, n64).warn  # refused again after a good pair: warns again


def test_match_settings_problems():
    for settings in (MatchSettings(method="x"), MatchSettings(temperature=0.0),
                     MatchSettings(ratio=1.5)):
        assert settings.problem()
        with pytest.raises(ValueError):
            FrameMatcher(settings)


def test_sequential_pairs_per_source():
    pairs = SequentialPairs()
    assert pairs.push("a0", "left") is None and pairs.push("b0", "right") is None
    assert pairs.push("a1", "left") == ("a0", "a1")
    assert pairs.push("a2", "left") == ("a1", "a2")
    assert pairs.sources == ["right", "left"]  # the last heard last


def test_sequential_pairs_forget_the_source_heard_from_longest_ago():
    pairs = SequentialPairs(max_sources=2)
    for frame, source in (("a0", "a"), ("b0", "b"), ("a1", "a"), ("c0", "c")):
        pairs.push(frame, source)
    assert pairs.sources == ["a", "c"]  # b was heard from longest ago
    assert pairs.push("b1", "b") is None and pairs.push("a2", "b") == ("b1", "a2")


def test_approximate_sync_pairs_within_slop_only():
    sync = ApproximateSync(slop=0.02, queue_size=3)
    assert sync.add(0, 1.00, "L1") is None
    assert sync.add(1, 1.01, "R1") == ("L1", "R1")
    assert sync.add(1, 2.00, "R2") is None
    assert sync.add(0, 2.05, "L2") is None  # 50 ms apart: beyond the slop
    assert sync.add(1, 2.06, "R3") == ("L2", "R3")
    assert sync.unpaired == 1  # R2 can no longer pair with anything
    assert sync.add(0, 3.0, "L3") is None and sync.add(0, 3.1, "L4") is None
    assert sync.add(0, 3.2, "L5") is None and sync.add(0, 3.3, "L6") is None
    assert sync.unpaired == 2  # the queue holds 3: L3 fell out
    assert sync.add(1, 3.21, "R4") == ("L5", "R4") and sync.unpaired == 3  # L4 passed over


def test_debug_drawings():
    gray = scene()
    canvas = draw_keypoints(gray, np.array([[10.0, 20.0]], np.float32))
    assert canvas.shape == (120, 160, 3) and canvas.dtype == np.uint8
    assert (canvas != np.dstack([gray] * 3)).any()
    side = draw_matches(gray, gray.astype(np.uint16) * 257, np.array([[5.0, 5.0]]),
                        np.array([[6.0, 6.0]]))
    assert side.shape == (120, 320, 3)


@pytest.mark.parametrize("images", [1, 2])  # one camera, or a rig's batch
def test_warm_up_chooses_at_the_given_size_before_any_image(images):
    auto = RANDOM.updated({"variant": "auto", "latency_budget_ms": 30.0,
                           "max_image_size": 128})
    calls = []

    def select(**kwargs):
        calls.append(kwargs)
        return Decision("N64", 30.0, True, "fake", [], [], "paper", "fake", 0.0)

    pipeline = FeaturePipeline(auto, select=select, features_cls=CLOUD)
    done = pipeline.warm_up((120, 160), images)
    assert [call["image_size"] for call in calls] == [(120, 160)]
    assert done.decision is pipeline.decision and pipeline.extractor.variant == "N64"
    # backend auto (pinned to torch in the suite) chose for the network size, 128x96 (once,
    # or once per input kind: gray and RGB)
    assert done.backend_decisions
    assert {choice.net_size for choice in done.backend_decisions} == {(96, 128)}
    frame = rosbags_image(scene(120, 160), "mono8")
    result = pipeline.process(frame) if images == 1 else pipeline.process_set([frame] * 2
                                                                              ).outcomes[0]
    assert result.variant == "N64" and result.decision is None  # nothing left to choose
    assert result.backend_decision is None and len(calls) == 1
    with pytest.raises(ValueError, match="less than 32 px"):
        pipeline.warm_up((16, 16))
