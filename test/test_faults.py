"""Fault injection (issue 10): hostile or broken weights, a CUDA out-of-memory frame, no GPU,
and signals during a live recording. What test_nodes*.py and test_bag_faults.py already cover
(bad weights at a run-time switch, device cuda without a GPU at start-up, signals during
``clidd-bag process``) is not repeated here."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
import torch
from bag_helpers import REPO, read_topic

from clidd_ros import build_model
from clidd_ros.extractor import Extractor
from clidd_ros.model import weights
from clidd_ros.model.weights import WeightsError, read_state_dict, sha256_of

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import Image, PointCloud2  # noqa: E402
from test_nodes import (  # noqa: E402
    extractor,
    image_msg,
    publish_until,
    publish_until_answered,
    scene,
    wait_for_diagnostics,
    wait_until,
    wait_until_matched,
)

from msg_adapters import pointcloud2_to_features  # noqa: E402

# ----------------------------------------------------------------------------- weights

@pytest.fixture
def shipped(weights_folder):
    """A private shipped-weights folder: A48.pt (random init) and a manifest entry for it;
    ``shipped(sha256)`` rewrites the manifest's hash."""
    folder = weights_folder
    torch.save(build_model("A48").state_dict(), folder / "A48.pt")

    def write_manifest(sha256: str) -> Path:
        (folder / "manifest.json").write_text(json.dumps({"variants": {"A48": {"sha256":
                                                                               sha256}}}))
        return folder / "A48.pt"

    write_manifest(sha256_of(folder / "A48.pt"))
    return write_manifest


def test_shipped_weights_with_a_wrong_hash_are_refused(shipped):
    path = weights.shipped_path("A48")
    assert Extractor("A48", device="cpu").weights_source == "shipped"  # the control: it loads
    shipped("0" * 64)
    with pytest.raises(WeightsError, match=f"sha256 mismatch for {path}: manifest says 0000"):
        Extractor("A48", device="cpu")
    shipped(sha256_of(path))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit flipped after the manifest was written
    path.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="sha256 mismatch"):
        Extractor("A48", device="cpu")


@pytest.mark.parametrize("keep", [0, 1, 64, 0.5, -1])
def test_truncated_weights_are_a_clear_error(tmp_path, keep):
    good = tmp_path / "good.pt"
    torch.save(build_model("A48").state_dict(), good)
    data = good.read_bytes()
    cut = int(len(data) * keep) if isinstance(keep, float) else keep % len(data)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[:cut])
    with pytest.raises(WeightsError, match=f"weights {truncated} is not a PyTorch checkpoint"):
        read_state_dict(truncated)


class _RunsCode:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _legacy_global_pickle(path: Path, marker: Path) -> None:
    """A protocol-0 pickle calling os.system, written opcode by opcode."""
    path.write_bytes(b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")


def _torch_zip_with_code(path: Path, marker: Path) -> None:
    """torch.save's zip layout with a code-running object beside real tensors."""
    torch.save({"stem.weight": torch.zeros(2), "hook": _RunsCode(marker)}, path)


def _tensor_rebuilt_through_eval(path: Path, marker: Path) -> None:
    """A valid zip whose data.pkl names builtins.eval as a tensor rebuild function."""
    torch.save({"w": torch.zeros(1)}, path)
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    pickle_name = next(name for name in entries if name.endswith("data.pkl"))
    payload = f"__import__('pathlib').Path({str(marker)!r}).touch()"
    entries[pickle_name] = (b"\x80\x02cbuiltins\neval\nq\x00X" + len(payload).to_bytes(4, "little")
                            + payload.encode() + b"q\x01\x85q\x02Rq\x03.")
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


@pytest.mark.parametrize("write", [_legacy_global_pickle, _torch_zip_with_code,
                                   _tensor_rebuilt_through_eval])
def test_pickles_carrying_code_are_refused_and_never_run(tmp_path, write):
    path, marker = tmp_path / "hostile.pt", tmp_path / "code-ran"
    write(path, marker)
    with pytest.raises(WeightsError, match=f"weights {path} (is not a PyTorch checkpoint|holds "
                       "Python objects, not only tensors: refused)"):
        read_state_dict(path)
    with pytest.raises(WeightsError):
        Extractor("A48", weights=str(path), device="cpu")
    assert not marker.exists(), "loading the weights executed code"


def test_a_state_dict_with_non_tensors_is_refused(tmp_path):
    path = tmp_path / "mixed.pt"
    torch.save({"stem.weight": torch.zeros(2), "note": "trained on friday"}, path)
    with pytest.raises(WeightsError, match="does not hold a state dict of tensors"):
        read_state_dict(path)


def test_switching_to_tampered_shipped_weights_keeps_the_running_model(ros, shipped):
    node = extractor(ros)  # weights "random"
    before = node.pipeline.extractor
    shipped("f" * 64)
    result = ros.set_parameters(node.get_name(), [Parameter("weights", value="")])
    assert not result.successful and "sha256 mismatch" in result.reason, result.reason
    assert node.pipeline.extractor is before and node.get_parameter("weights").value == "random"
    shipped(sha256_of(weights.shipped_path("A48")))
    result = ros.set_parameters(node.get_name(), [Parameter("weights", value="")])
    assert result.successful, result.reason
    assert node.pipeline.extractor.weights_source == "shipped"


# ----------------------------------------------------------------------------- device

@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_device_auto_without_gpu_logs_the_cpu_fallback(ros, capfd):
    node = extractor(ros, Parameter("device", value="auto"))
    assert node.pipeline.extractor.device.type == "cpu"
    assert wait_until(lambda: "no CUDA GPU found, falling back to CPU" in capfd.readouterr().err,
                      5.0)


def test_cuda_out_of_memory_in_a_frame_is_counted_and_the_node_continues(ros, monkeypatch):
    """A CUDA OOM is simulated (no GPU needed): the first frame raises it inside the
    Extractor; that frame counts as failed, the next one is processed."""
    call = Extractor.__call__
    raised = []

    def out_of_memory_once(self, image):
        if not raised:
            raised.append(image.shape)
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB "
                                              "(simulated)")
        return call(self, image)

    node = extractor(ros, Parameter("diagnostics_period", value=0.2))
    monkeypatch.setattr(Extractor, "__call__", out_of_memory_once)
    features = ros.collect(PointCloud2, "features")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    publish_until(pub, image_msg(scene(), "mono8", sec=1), features)
    assert raised and node.health.counters.snapshot()["failed"] == 1
    wait_for_diagnostics(diagnostics, "extractor", lambda v: int(v.get("failed", 0)) == 1
                         and int(v.get("processed", 0)) >= 1)
    answer = publish_until_answered(pub, image_msg(scene(), "mono8", sec=2), features)
    assert pointcloud2_to_features(answer).stamp == (2, 500)


# ----------------------------------------------------------------------------- shutdown

@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_a_live_recording_keeps_a_valid_bag_of_everything(ros, tmp_path,
                                                                          signum):
    """image -> extractor node -> features, recorded live by ``clidd-bag record --topics``;
    the signal ends the recording with exit 128 + signal and a closed bag holding every
    features message published before it."""
    node = extractor(ros, Parameter("max_keypoints", value=64))
    features = ros.collect(PointCloud2, "features", 50)
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    output, log = tmp_path / "live", tmp_path / "record.log"
    with open(log, "w") as stream:
        recorder = subprocess.Popen(
            [sys.executable, "-m", "clidd_ros.tools.bag_cli", "record", str(output), "--topics",
             "/features", "--discovery-timeout", "60"], stdout=stream, stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1"), cwd=REPO)
    try:
        assert wait_until(lambda: "recording" in log.read_text(), 60), log.read_text()
        wait_until_matched(node, "/features", 2, "the recorder")
        publish_until(pub, image_msg(scene(), "mono8", sec=1), features)
        for sec in range(2, 6):
            count = len(features)
            pub.publish(image_msg(scene(seed=sec), "mono8", sec=sec))
            wait_until(lambda c=count: len(features) > c, 5.0)
        time.sleep(1.0)  # what the probe got, the recorder got (reliable features QoS)
        recorder.send_signal(signum)
        assert recorder.wait(60) == 128 + signum, log.read_text()
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    assert "Traceback" not in log.read_text()
    recorded = [pointcloud2_to_features(msg) for _, msg in read_topic(output, "/features")]
    assert sorted(f.stamp for f in recorded) == sorted(
        pointcloud2_to_features(msg).stamp for msg in features)
    assert len(recorded) >= 2 and all(f.variant == "A48" for f in recorded)
