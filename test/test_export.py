"""`clidd-export onnx`: the graphs + a JSON sidecar, onnx.checker-clean, equal to torch."""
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

from clidd_ros.backends import engine_installed
from clidd_ros.engines.export import (
    DENSE_GRAPHS,
    DENSE_OUTPUTS,
    TOP_K_OUTPUTS,
    Selection,
    check_onnx,
    export_onnx,
    graph_paths,
    parameters_sha256,
)
from clidd_ros.engines.runners import RUNNERS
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
    """Dense outputs (of the float and the uint8 RGB graph) and descriptors at torch's
    keypoints within 1e-4 of the torch path; a selection in the graphs, torch's on their
    logits."""
    tensor = image_to_tensor(image)
    net_size = tuple(tensor.shape[-2:])
    with torch.inference_mode():
        levels = extractor.model.backbone(tensor)
        logits = extractor.model.detect(levels)
        # The 1024 best pixels without NMS: as many keypoints with random weights too.
        keypoints = select_keypoints(logits, 1024, nms_radius=0)[0][0][None]
        reference = extractor.model.describe(levels, keypoints, net_size, backend="torch")
    dense = _session(paths["dense"]).run(None, {"image": tensor.numpy()})
    rgb8 = _session(paths["dense_rgb8"]).run(None, {"image": image[None]})
    for outputs in (dense, rgb8):
        if len(outputs) > len(DENSE_OUTPUTS):  # exported with the keypoint selection
            assert_selection_is_torchs(outputs[0], *outputs[len(DENSE_OUTPUTS):], radius=2)
        for got, want in zip(outputs[:len(DENSE_OUTPUTS)], [logits, *levels], strict=True):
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
    sidecar = export_onnx(extractor.model, SIZE, tmp_path, "g", weights="random",
                          selection=Selection(1024, 2))
    paths = graph_paths(tmp_path, "g")
    check_onnx(paths)
    assert sidecar["variant"] == variant and sidecar["descriptor_dim"] == VARIANTS[variant].c_desc
    assert sidecar["parameters_sha256"] == parameters_sha256(extractor.model)
    rgb = procedural_texture(*SIZE, seed=3)
    assert_graphs_match_torch(extractor, paths, rgb)
    assert_gray_graph_matches_torch(extractor, paths, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))


def assert_gray_graph_matches_torch(extractor: Extractor, paths, gray: np.ndarray) -> None:
    """dense_gray on one channel, and dense_gray8 on the uint8 image, = torch on the gray
    image in all three channels."""
    with torch.inference_mode():
        levels = extractor.model.backbone(image_to_tensor(gray))
        want = [extractor.model.detect(levels), *levels]
    one_channel = image_to_tensor(gray, gray_channels=1)
    assert one_channel.shape[1] == 1
    for got in (_session(paths["dense_gray"]).run(None, {"image": one_channel.numpy()}),
                _session(paths["dense_gray8"]).run(None, {"image": gray[None]})):
        if len(got) > len(DENSE_OUTPUTS):
            assert_selection_is_torchs(got[0], *got[len(DENSE_OUTPUTS):], radius=2)
        for got_part, want_part in zip(got[:len(DENSE_OUTPUTS)], want, strict=True):
            np.testing.assert_allclose(got_part, want_part.numpy(), rtol=0, atol=TOL)


def assert_selection_is_torchs(logits: np.ndarray, top_scores: np.ndarray,
                               top_indices: np.ndarray, radius: int) -> None:
    """The graph's (1, K) top-k is select_keypoints' on the graph's own (1, 1, H, W) logits:
    the same scores, bit for bit, -inf past the survivors, and the same pixels, but where
    several tie with the K-th score (either may be cut)."""
    (keypoints, scores), = select_keypoints(torch.from_numpy(logits), top_scores.shape[1],
                                            radius)
    found = np.isfinite(top_scores[0])
    assert found.sum() == len(scores) and not found[len(scores):].any()
    np.testing.assert_array_equal(top_scores[0, found], scores.numpy())
    width = logits.shape[-1]
    want = {(int(x), int(y)) for x, y in keypoints[scores > scores.min()]}
    got = {(int(i % width), int(i // width))
           for i, score in zip(top_indices[0, found], top_scores[0, found], strict=True)
           if score > scores.min()}
    assert got == want
    np.testing.assert_array_equal(logits.reshape(-1)[top_indices[0, found]], top_scores[0, found])


def tie_logits(model) -> None:
    """Scale the detection head's last convolution down onto a bias of 1: the logits are 1 plus
    less than float32 can hold around 1 in most places, so wide areas tie exactly."""
    last = model.score_head[2]
    with torch.no_grad():
        last.weight.mul_(3e-7 / last.weight.abs().max())
        last.bias.fill_(1.0)


@pytest.mark.parametrize(("radius", "top_k"), [(0, 300), (1, 300), (2, 300), (3, 1000)])
@pytest.mark.parametrize("ties", [False, True], ids=["textured", "ties"])
def test_keypoint_selection_in_the_dense_graphs_is_torchs(radius, top_k, ties, tmp_path):
    """NMS, border and top-k inside every dense graph select what select_keypoints selects on
    the graph's own logits (edges, exact ties and fewer survivors than K included), in every
    installed engine; the uint8 graphs equal the float ones."""
    torch.manual_seed(radius)
    extractor = Extractor("N64", weights="random", device="cpu", backend="torch")
    if ties:
        tie_logits(extractor.model)
    sidecar = export_onnx(extractor.model, SIZE, tmp_path, "g",
                          selection=Selection(top_k, radius))
    paths = graph_paths(tmp_path, "g")
    check_onnx(paths)
    inside = sidecar["dense_graph_includes"]
    assert (inside["nms_radius"], inside["border_px"], inside["top_k"]) == (radius, 4, top_k)
    for part in DENSE_GRAPHS:
        assert list(sidecar[part]["outputs"]) == [*DENSE_OUTPUTS, *TOP_K_OUTPUTS]
        assert sidecar[part]["outputs"]["top_indices"] == {"shape": [1, top_k], "dtype": "int64"}
    rgb = procedural_texture(*SIZE, seed=radius)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    images = {"dense": image_to_tensor(rgb).numpy(), "dense_rgb8": rgb[None],
              "dense_gray": image_to_tensor(gray, gray_channels=1).numpy(),
              "dense_gray8": gray[None]}
    for engine, runner in RUNNERS.items():
        if not engine_installed(engine):
            continue
        graphs = runner(paths, threads=1)
        outputs = {part: graphs.dense(image) for part, image in images.items()}
        for part, (logits, *_, top_scores, top_indices) in outputs.items():
            assert top_indices.dtype == np.int64, (engine, part)
            assert_selection_is_torchs(logits, top_scores, top_indices, radius)
            if ties:  # wide plateaus of exactly equal logits, every pixel of them kept
                assert len(np.unique(logits)) < logits.size / 10, engine
        for uint8, float32 in (("dense_rgb8", "dense"), ("dense_gray8", "dense_gray")):
            *got, got_indices = outputs[uint8]
            *want, want_indices = outputs[float32]
            for got_part, want_part in zip(got, want, strict=True):
                np.testing.assert_allclose(got_part, want_part, rtol=0, atol=TOL, err_msg=engine)
            # The order of pixels whose scores tie within TOL may differ (rounding differs
            # between the graphs, and between CPUs): a different index must hold a score
            # equal to the one wanted there.
            differs = got_indices != want_indices
            np.testing.assert_allclose(want[0].reshape(-1)[got_indices[differs]],
                                       want[-1][differs], rtol=0, atol=TOL, err_msg=engine)
    if radius == 3 and not ties:  # fewer pixels survive NMS than the top-k asks for
        assert not np.isfinite(outputs["dense"][-2]).all()


def test_describe_graph_takes_any_keypoint_count_and_batch(tmp_path):
    """The describe graph's N and B are dynamic: more keypoints than the example had (and
    than one torch chunk), two images."""
    torch.manual_seed(0)
    extractor = Extractor("T64", weights="random", device="cpu", backend="torch")
    export_onnx(extractor.model, SIZE, tmp_path, "g")
    paths = graph_paths(tmp_path, "g")
    images = torch.stack([image_to_tensor(procedural_texture(*SIZE, seed=s))[0] for s in (1, 2)])
    session = _session(paths["dense"])  # a batch of 1: one image after the other
    dense = [np.concatenate(parts) for parts in
             zip(*(session.run(None, {"image": images[b:b + 1].numpy()}) for b in (0, 1)))]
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
    for part in (*DENSE_GRAPHS, "describe"):
        assert sidecar[part]["sha256"] == sha256_of(paths[part])
    assert sidecar["dense_gray"]["inputs"]["image"] == {
        "shape": [1, 1, 224, 320], "dtype": "float32", "layout": "NCHW", "range": "[0, 1]"}
    assert sidecar["dense_rgb8"]["inputs"]["image"] == {
        "shape": [1, 224, 320, 3], "dtype": "uint8", "layout": "NHWC", "range": "[0, 255]"}
    assert sidecar["dense_gray8"]["inputs"]["image"]["shape"] == [1, 224, 320]
    # By default the graphs select the Extractor's default keypoints (1024, NMS radius 2).
    assert sidecar["dense_graph_includes"] == {
        "input_conversion": ("dense_rgb8 and dense_gray8 only: uint8 NHWC / NHW -> "
                             "float32 NCHW / 255"),
        "nms_radius": 2, "border_px": 4, "top_k": 1024, "score_threshold": False,
        "subpixel": False}
    assert list(sidecar["dense"]["outputs"]) == ["logits", "level1", "level2", "level3",
                                                 "top_scores", "top_indices"]
    assert sidecar["describe"]["outputs"]["descriptors"]["shape"] == ["batch", "keypoints", 48]
    extractor = Extractor("A48", device="cpu", backend="torch")
    assert sidecar["parameters_sha256"] == parameters_sha256(extractor.model)
    image = cv2.resize(procedural_texture(300, 400, seed=9), (320, 224),
                       interpolation=cv2.INTER_AREA)
    assert_graphs_match_torch(extractor, paths, image)
    assert_sidecar_subpixel_step_gives_the_extractors_keypoints(extractor, paths, image)


def assert_sidecar_subpixel_step_gives_the_extractors_keypoints(extractor, paths, image):
    """A consumer of the graphs who follows the sidecar's "subpixel" recipe (written out here
    in numpy) gets the keypoints and descriptors of the extractor's default, sub-pixel ones."""
    assert extractor.subpixel and "softmax" in json.loads(
        paths["sidecar"].read_text())["postprocess"]["subpixel"]
    logits, *levels, top_scores, top_indices = _session(paths["dense_rgb8"]).run(
        None, {"image": image[None]})
    height, width = logits.shape[-2:]
    kept = top_indices[0][np.isfinite(top_scores[0])]
    pixels = np.stack([kept % width, kept // width], axis=1)
    r = max(extractor.nms_radius, 1)
    dy, dx = (d.ravel() for d in np.mgrid[-r:r + 1, -r:r + 1])
    window = logits[0, 0][np.clip(pixels[:, 1:] + dy, 0, height - 1),
                          np.clip(pixels[:, :1] + dx, 0, width - 1)]
    weights = np.exp(window - window.max(axis=1, keepdims=True))
    weights /= weights.sum(axis=1, keepdims=True)
    keypoints = pixels + np.stack([(weights * dx).sum(1), (weights * dy).sum(1)], axis=1)
    descriptors = _session(paths["describe"]).run(None, {
        "level1": levels[0], "level2": levels[1], "level3": levels[2],
        "keypoints": keypoints[None].astype(np.float32)})[0][0]
    features = extractor(image)
    distance = np.abs(features.keypoints[:, None] - keypoints[None]).max(axis=2)
    nearest = distance.argmin(axis=1)
    assert len(features) == len(keypoints) > 500
    np.testing.assert_array_less(distance[np.arange(len(nearest)), nearest], 1e-3)
    assert len(np.unique(nearest)) == len(nearest)
    np.testing.assert_allclose(features.descriptors, descriptors[nearest], rtol=0, atol=TOL)


def test_shipped_a48_on_a_real_photograph(shared_dir, tmp_path):
    photos = sorted((shared_dir / "data" / "images" / "val").glob("*.jpg"))
    if not photos:
        pytest.skip("no validation photographs in ../shared")
    rgb = cv2.cvtColor(cv2.imread(str(photos[0])), cv2.COLOR_BGR2RGB)
    image = cv2.resize(rgb, (320, 224), interpolation=cv2.INTER_AREA)
    extractor = Extractor("A48", device="cpu", backend="torch")
    export_onnx(extractor.model, (224, 320), tmp_path, "g")
    assert_graphs_match_torch(extractor, graph_paths(tmp_path, "g"), image)


def test_cli_exports_without_selection(tmp_path, capsys):
    assert export_main(["onnx", "--weights", "random", "--height", "64", "--width", "96",
                        "--keypoints", "0", "--out", str(tmp_path), "--prefix", "g"]) == 0
    assert "no keypoint selection inside" in capsys.readouterr().out
    sidecar = json.loads(graph_paths(tmp_path, "g")["sidecar"].read_text())
    inside = sidecar["dense_graph_includes"]
    assert (inside["nms_radius"], inside["border_px"], inside["top_k"]) == (None, None, None)
    assert list(sidecar["dense"]["outputs"]) == ["logits", "level1", "level2", "level3"]
    assert len(_session(graph_paths(tmp_path, "g")["dense"]).get_outputs()) == 4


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
    assert export_main(["onnx", "--weights", "random", "--height", "64", "--width", "64",
                        "--nms-radius", "-1", "--out", str(tmp_path)]) == 2
    assert "must be >= 0" in capsys.readouterr().err
    assert export_main(["onnx", "--weights", "random", "--height", "32", "--width", "32",
                        "--keypoints", "2000", "--out", str(tmp_path)]) == 2
    assert "more than the 1024 pixels" in capsys.readouterr().err


def test_cli_keeps_an_earlier_export_unless_told_to_overwrite(tmp_path, capsys):
    args = ["onnx", "--weights", "random", "--height", "64", "--width", "64", "--keypoints",
            "0", "--no-check", "--out", str(tmp_path), "--prefix", "g"]
    assert export_main(args) == 0
    paths = graph_paths(tmp_path, "g")
    assert "replacing" not in capsys.readouterr().out
    before = {part: path.read_bytes() for part, path in paths.items()}
    assert export_main(args) == 2  # another random network: would replace every file
    assert capsys.readouterr().err == (
        f"clidd-export: {paths['dense']} and 5 more files of an earlier export exist: kept; "
        "pass --overwrite to replace them, or another --out or --prefix\n")
    assert {part: path.read_bytes() for part, path in paths.items()} == before
    assert export_main([*args, "--overwrite"]) == 0
    assert "replacing 6 files of an earlier export" in capsys.readouterr().out
    assert paths["dense"].read_bytes() != before["dense"]
    assert export_main([*args[:-1], "other"]) == 0  # another prefix in the same folder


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
