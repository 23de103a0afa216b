"""`clidd-export onnx`: two graphs + a JSON sidecar, onnx.checker-clean, equal to torch."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from clidd_ros.engines.export import check_onnx, export_onnx, graph_paths, parameters_sha256
from clidd_ros.extractor import Extractor, image_to_tensor
from clidd_ros.model.config import VARIANTS
from clidd_ros.model.postprocess import select_keypoints
from clidd_ros.model.weights import load_manifest, sha256_of
from clidd_ros.render import procedural_texture
from clidd_ros.tools.export_cli import main as export_main

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

SIZE = (128, 160)  # small: every variant exports and runs in about a second here
TOL = 1e-4


def _session(path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def assert_graphs_match_torch(extractor: Extractor, paths, image: np.ndarray) -> None:
    """Dense outputs and descriptors at torch's keypoints within 1e-4 of the torch path."""
    tensor = image_to_tensor(image)
    net_size = tuple(tensor.shape[-2:])
    with torch.inference_mode():
        levels = extractor.model.backbone(tensor)
        logits = extractor.model.detect(levels)
        # The 1024 best pixels without NMS: as many keypoints with random weights too.
        keypoints = select_keypoints(logits, 1024, nms_radius=0)[0][0][None]
        reference = extractor.model.describe(levels, keypoints, net_size, backend="torch")
    dense = _session(paths["dense"]).run(None, {"image": tensor.numpy()})
    for got, want in zip(dense, [logits, *levels], strict=True):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=TOL)
    feeds = {"level1": dense[1], "level2": dense[2], "level3": dense[3],
             "keypoints": keypoints.numpy()}
    descriptors = _session(paths["describe"]).run(None, feeds)[0]
    assert descriptors.shape == (1, len(keypoints[0]), extractor.descriptor_dim)
    assert len(keypoints[0]) == 1024
    np.testing.assert_allclose(descriptors, reference.numpy(), rtol=0, atol=TOL)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=-1), 1.0, atol=1e-5)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_exports_checked_and_equal_to_torch(variant, tmp_path):
    torch.manual_seed(VARIANTS[variant].c_sum)
    extractor = Extractor(variant, weights="random", device="cpu", backend="torch")
    sidecar = export_onnx(extractor.model, SIZE, tmp_path, "g", weights="random")
    paths = graph_paths(tmp_path, "g")
    check_onnx(paths)
    assert sidecar["variant"] == variant and sidecar["descriptor_dim"] == VARIANTS[variant].c_desc
    assert sidecar["parameters_sha256"] == parameters_sha256(extractor.model)
    rgb = procedural_texture(*SIZE, seed=3)
    assert_graphs_match_torch(extractor, paths, rgb)
    assert_gray_graph_matches_torch(extractor, paths, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))


def assert_gray_graph_matches_torch(extractor: Extractor, paths, gray: np.ndarray) -> None:
    """dense_gray on one channel = torch on the gray image in all three channels."""
    with torch.inference_mode():
        levels = extractor.model.backbone(image_to_tensor(gray))
        want = [extractor.model.detect(levels), *levels]
    one_channel = image_to_tensor(gray, gray_channels=1)
    assert one_channel.shape[1] == 1
    got = _session(paths["dense_gray"]).run(None, {"image": one_channel.numpy()})
    for got_part, want_part in zip(got, want, strict=True):
        np.testing.assert_allclose(got_part, want_part.numpy(), rtol=0, atol=TOL)


def test_describe_graph_takes_any_keypoint_count_and_batch(tmp_path):
    """N and B are dynamic: more keypoints than the example had (and than one torch chunk)."""
    torch.manual_seed(0)
    extractor = Extractor("T64", weights="random", device="cpu", backend="torch")
    export_onnx(extractor.model, SIZE, tmp_path, "g")
    paths = graph_paths(tmp_path, "g")
    images = torch.stack([image_to_tensor(procedural_texture(*SIZE, seed=s))[0] for s in (1, 2)])
    dense = _session(paths["dense"]).run(None, {"image": images.numpy()})
    keypoints = torch.rand(2, 2500, 2, generator=torch.Generator().manual_seed(1))
    keypoints *= torch.tensor([SIZE[1] - 1.0, SIZE[0] - 1.0])
    feeds = {"level1": dense[1], "level2": dense[2], "level3": dense[3],
             "keypoints": keypoints.numpy()}
    got = _session(paths["describe"]).run(None, feeds)[0]
    with torch.inference_mode():
        levels = extractor.model.backbone(images)
        want = extractor.model.describe(levels, keypoints, SIZE, backend="torch")
    assert got.shape == (2, 2500, 64)
    np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=TOL)


def test_cli_exports_shipped_a48_with_sidecar(tmp_path, capsys):
    out = tmp_path / "deploy"
    assert export_main(["onnx", "--variant", "a48", "--height", "224", "--width", "320",
                        "--out", str(out)]) == 0
    prefix = "clidd_A48_224x320"
    paths = graph_paths(out, prefix)
    printed = capsys.readouterr().out
    assert "checked with onnx.checker" in printed and str(paths["dense"]) in printed
    sidecar = json.loads(paths["sidecar"].read_text())
    assert sidecar["variant"] == "A48" and sidecar["network_size"] == {"height": 224,
                                                                        "width": 320}
    assert sidecar["weights"] == "shipped"
    assert sidecar["weights_sha256"] == load_manifest()["variants"]["A48"]["sha256"]
    assert sidecar["opset"] == 17
    for part in ("dense", "dense_gray", "describe"):
        assert sidecar[part]["sha256"] == sha256_of(paths[part])
    assert sidecar["dense_gray"]["inputs"]["image"]["shape"] == ["batch", 1, 224, 320]
    assert list(sidecar["dense"]["outputs"]) == ["logits", "level1", "level2", "level3"]
    assert sidecar["describe"]["outputs"]["descriptors"]["shape"] == ["batch", "keypoints", 48]
    extractor = Extractor("A48", device="cpu", backend="torch")
    assert sidecar["parameters_sha256"] == parameters_sha256(extractor.model)
    image = cv2.resize(procedural_texture(300, 400, seed=9), (320, 224),
                       interpolation=cv2.INTER_AREA)
    assert_graphs_match_torch(extractor, paths, image)


def test_shipped_a48_on_a_real_photograph(shared_dir, tmp_path):
    photos = sorted((shared_dir / "data" / "images" / "val").glob("*.jpg"))
    if not photos:
        pytest.skip("no validation photographs in ../shared")
    rgb = cv2.cvtColor(cv2.imread(str(photos[0])), cv2.COLOR_BGR2RGB)
    image = cv2.resize(rgb, (320, 224), interpolation=cv2.INTER_AREA)
    extractor = Extractor("A48", device="cpu", backend="torch")
    export_onnx(extractor.model, (224, 320), tmp_path, "g")
    assert_graphs_match_torch(extractor, graph_paths(tmp_path, "g"), image)


def test_cli_refuses_bad_sizes_and_weights(tmp_path, capsys):
    assert export_main(["onnx", "--height", "100", "--width", "160", "--out",
                        str(tmp_path)]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert export_main(["onnx", "--weights", str(tmp_path / "missing.pt"), "--height", "64",
                        "--width", "64", "--out", str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err
    assert export_main(["onnx", "--weights", "random", "--height", "64", "--width", "64",
                        "--opset", "15", "--out", str(tmp_path)]) == 2
    assert "opset" in capsys.readouterr().err


def test_checking_without_onnx_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(RuntimeError, match=r"pip install \.\[engines\]"):
        check_onnx(graph_paths(tmp_path, "g"))


def test_installed_command_answers_help():
    executable = Path(sys.executable).parent / "clidd-export"
    if not executable.is_file():
        pytest.skip("clidd-export is not installed here (pip install -e . / make venv)")
    result = subprocess.run([str(executable), "onnx", "--help"], capture_output=True, text=True,
                            timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr
    assert "--variant" in result.stdout and "--out" in result.stdout
