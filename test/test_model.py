"""CLIDD network: parameter counts, state-dict layout, keypoint convention, input errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from clidd_ros import Extractor
from clidd_ros.model import VARIANTS, build_model, count_parameters, fuse_bn
from clidd_ros.model.config import PAPER_PARAMS_M, get_config
from clidd_ros.model.postprocess import select_keypoints
from clidd_ros.model.weights import WeightsError

TRAINING_FORM_TOTALS = {
    "A48": 4284, "N64": 19188, "T64": 43260, "S64": 99708, "M64": 167988, "L64": 347508,
    "G128": 2254852, "E128": 3509508, "U128": 4401732,
}


def _printed_precision(value: float) -> float:
    """Half a unit of the last printed digit of a table entry (e.g. 0.00123 -> 5e-6)."""
    digits = len(f"{value}".split(".")[1])
    return 0.5 * 10 ** -digits + 1e-12


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_parameter_counts_match_paper(variant):
    model = build_model(variant)
    assert count_parameters(model)["total"] == TRAINING_FORM_TOTALS[variant]
    deployed = count_parameters(fuse_bn(model))
    for part, printed in zip(("backbone", "detect", "desc", "total"), PAPER_PARAMS_M[variant]):
        assert abs(deployed[part] / 1e6 - printed) <= _printed_precision(printed), (part, deployed)
    assert deployed["total"] == 4252 or variant != "A48"


def _randomised_bn(model):
    """Non-trivial BatchNorm statistics so that folding is actually exercised."""
    generator = torch.Generator().manual_seed(0)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.copy_(torch.randn(module.num_features, generator=generator) * 0.1)
            module.running_var.copy_(torch.rand(module.num_features, generator=generator) + 0.5)
            module.weight.data.copy_(torch.rand(module.num_features, generator=generator) + 0.5)
            module.bias.data.copy_(torch.randn(module.num_features, generator=generator) * 0.1)
    return model.eval()


@pytest.mark.parametrize("variant", ["A48", "M64"])
def test_fuse_bn_preserves_outputs(variant):
    torch.manual_seed(0)
    model = _randomised_bn(build_model(variant))
    fused = fuse_bn(model)
    image = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        logits, levels = model(image)
        logits_f, levels_f = fused(image)
        kps = torch.tensor([[[10.0, 20.0], [50.0, 33.0], [0.0, 63.0]]])
        desc = model.describe(levels, kps, (64, 96))
        desc_f = fused.describe(levels_f, kps, (64, 96))
    assert torch.allclose(logits, logits_f, atol=1e-5)
    assert torch.allclose(desc, desc_f, atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())


def official_layout_state_dict(variant: str) -> dict[str, torch.Tensor]:
    """A state dict written key by key from the authors' documented layout (not from our
    module), so a renamed or reshaped module of ours makes the strict load fail."""
    cfg = get_config(variant)
    c1, c2, c3 = cfg.channels
    sd: dict[str, torch.Tensor] = {}

    def conv_bn(prefix, c_in, c_out, k):
        sd[f"{prefix}.0.weight"] = torch.randn(c_out, c_in, k, k)
        for name, shape in (("weight", c_out), ("bias", c_out), ("running_mean", c_out),
                            ("running_var", c_out)):
            sd[f"{prefix}.1.{name}"] = torch.rand(shape) + 0.5
        sd[f"{prefix}.1.num_batches_tracked"] = torch.tensor(0)

    def resnet(prefix, c_in, c_out):
        conv_bn(f"{prefix}.layer", c_in, c_out, 3)
        sd[f"{prefix}.layer.3.weight"] = torch.randn(c_out, c_out, 3, 3)
        for name in ("weight", "bias", "running_mean", "running_var"):
            sd[f"{prefix}.layer.4.{name}"] = torch.rand(c_out) + 0.5
        sd[f"{prefix}.layer.4.num_batches_tracked"] = torch.tensor(0)
        if c_in != c_out:
            sd[f"{prefix}.skip.weight"] = torch.randn(c_out, c_in, 1, 1)
            sd[f"{prefix}.skip.bias"] = torch.randn(c_out)

    conv_bn("block1.0.layer", 3, c1, 4)
    conv_bn("block1.1.layer", c1, c1, 3)
    resnet("block1.2", c1, c1)
    for i in range(cfg.r2):
        resnet(f"block2.{i + 1}", c1 if i == 0 else c2, c2)
    for i in range(cfg.r3):
        resnet(f"block3.{i + 1}", c2 if i == 0 else c3, c3)
    for i, c in enumerate((c1, c2, c3), start=1):
        sd[f"conv{i}.weight"] = torch.randn(cfg.c_det, c, 1, 1)
        sd[f"conv{i}.bias"] = torch.randn(cfg.c_det)
    sd["score_head.0.weight"] = torch.randn(cfg.c_det, cfg.c_det, 3, 3)
    sd["score_head.0.bias"] = torch.randn(cfg.c_det)
    sd["score_head.2.weight"] = torch.randn(4, cfg.c_det, 3, 3)
    sd["score_head.2.bias"] = torch.randn(4)
    sd["dcn.weight"] = torch.randn(6 * cfg.m, cfg.c_sum, 1, 1) * 0.01
    sd["dcn.bias"] = torch.randn(6 * cfg.m)
    sd["post_conv.weight"] = torch.randn(cfg.c_desc, cfg.c_sum, 1, cfg.m)
    sd["post_conv.bias"] = torch.randn(cfg.c_desc)
    return sd


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_official_layout_loads_strict(variant, tmp_path):
    state = official_layout_state_dict(variant)
    build_model(variant).load_state_dict(state, strict=True)
    path = tmp_path / f"{variant}.pth"
    torch.save(state, path)
    extractor = Extractor(variant, weights=path, device="cpu")
    assert extractor.descriptor_dim == get_config(variant).c_desc
    extractor.load_official(path)


def _weights_error(weights, variant: str = "A48") -> str:
    """The message Extractor gives for ``weights``: one line, never torch's advice to load it
    with weights_only=False."""
    with pytest.raises(WeightsError) as caught:
        Extractor(variant, weights=weights, device="cpu")
    message = str(caught.value)
    assert "\n" not in message and "weights_only=False" not in message.replace(" ", "")
    assert "arbitrary code" not in message
    return message


def test_wrong_layout_and_missing_file_are_clear_errors(tmp_path):
    path = tmp_path / "N64.pth"
    torch.save(official_layout_state_dict("N64"), path)
    assert _weights_error(path) == (f"{path}: this is an N64 checkpoint, not A48; "
                                    "set variant:=N64")
    assert "not found" in _weights_error(tmp_path / "nope.pth")


@pytest.mark.parametrize("variant", ["M64", "T64", "U128"])
def test_another_variants_checkpoint_names_it_in_one_line(variant, tmp_path):
    path = tmp_path / "weights.pt"
    torch.save(official_layout_state_dict(variant), path)
    article = "a" if variant[0] in "TU" else "an"
    assert _weights_error(path).endswith(
        f"this is {article} {variant} checkpoint, not A48; set variant:={variant}")


def test_files_that_are_no_checkpoint_are_named_as_such(tmp_path):
    import os
    import pickle

    text = tmp_path / "bad.pt"
    text.write_text("not weights\n")
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    plain_pickle = tmp_path / "plain.pkl"
    plain_pickle.write_bytes(pickle.dumps({"weight": [1.0, 2.0]}))
    checkpoint = tmp_path / "M64.pt"
    torch.save(official_layout_state_dict("M64"), checkpoint)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(checkpoint.read_bytes()[:checkpoint.stat().st_size // 2])
    for path in (text, empty, plain_pickle, truncated):
        assert _weights_error(path).startswith(f"weights {path} is not a PyTorch checkpoint")
    assert _weights_error(tmp_path) == (f"weights {tmp_path} is a directory; give the weights "
                                        "file (.pt) in it")

    class RunsCode:
        def __reduce__(self):
            return (os.getcwd, ())

    hostile = tmp_path / "hostile.pt"
    torch.save({"weight": RunsCode()}, hostile)
    assert _weights_error(hostile) == (f"weights {hostile} holds Python objects, not only "
                                       "tensors: refused (weights are read tensors-only, so "
                                       "no code in a file ever runs)")


def test_a_partial_state_dict_says_what_does_not_fit_in_one_line(tmp_path):
    state = official_layout_state_dict("A48")
    del state["post_conv.bias"]
    state["block1.0.layer.0.weight"] = torch.zeros(3)
    state["extra"] = torch.zeros(1)
    path = tmp_path / "partial.pt"
    torch.save(state, path)
    message = _weights_error(path)
    assert message.startswith(f"{path} does not fit A48: parameters 1 missing (first "
                              "post_conv.bias), 1 unexpected (first extra), 1 of another shape "
                              "(first block1.0.layer.0.weight: file [3], A48 [")


def test_unknown_variant_is_rejected():
    with pytest.raises(ValueError, match="unknown variant"):
        Extractor("Z99", weights="random")


def test_keypoints_from_synthetic_logit_map():
    logits = -5.0 - torch.rand(1, 1, 64, 64, generator=torch.Generator().manual_seed(0))
    peaks = [(10, 20), (40, 12), (30, 50)]
    for i, (x, y) in enumerate(peaks):
        logits[0, 0, y, x] = 5.0 + i
    logits[0, 0, 1, 1] = 100.0  # inside the 4-pixel border: removed
    (kps, scores), = select_keypoints(logits, max_keypoints=3, nms_radius=2)
    assert sorted(map(tuple, kps.int().tolist())) == sorted(peaks)
    assert scores.tolist() == sorted(scores.tolist(), reverse=True)
    (kps, _), = select_keypoints(logits, max_keypoints=10, nms_radius=2, score_threshold=5.5)
    assert len(kps) == 2


class _PeakDetector(torch.nn.Module):
    """Replaces the detection head with a map that peaks at one known network pixel."""

    def __init__(self, x: int, y: int):
        super().__init__()
        self.x, self.y = x, y

    def forward(self, levels):
        h, w = levels[0].shape[-2] * 2, levels[0].shape[-1] * 2
        logits = torch.full((levels[0].shape[0], 1, h, w), -1.0)
        logits[:, :, self.y, self.x] = 1.0
        return logits


@pytest.mark.parametrize("size", [(100, 130), (64, 64), (97, 250)])
def test_keypoints_map_back_to_input_pixels(size):
    height, width = size
    extractor = Extractor("A48", weights="random", device="cpu", max_keypoints=1)
    net_h, net_w = height // 32 * 32, width // 32 * 32
    x_net, y_net = net_w // 2, net_h // 2
    # Instance attribute (not a registered submodule) so it shadows CLIDD.detect.
    object.__setattr__(extractor.model, "detect", _PeakDetector(x_net, y_net))
    features = extractor(np.zeros((height, width), np.uint8))
    expected = ((x_net + 0.5) * width / net_w - 0.5, (y_net + 0.5) * height / net_h - 0.5)
    np.testing.assert_allclose(features.keypoints[0], expected, atol=1e-4)


def test_zero_keypoints_give_empty_arrays():
    extractor = Extractor("N64", weights="random", device="cpu", score_threshold=1e9)
    features = extractor(np.zeros((64, 64), np.uint8))
    assert features.keypoints.shape == (0, 2) and features.keypoints.dtype == np.float32
    assert features.scores.shape == (0,) and features.scores.dtype == np.float32
    assert features.descriptors.shape == (0, 64) and features.descriptors.dtype == np.float32


@pytest.mark.parametrize("image, message", [
    (np.zeros((20, 100), np.uint8), "at least 32"),
    (np.zeros((64, 64), np.int32), "uint8, uint16 or float32"),
    (np.zeros((64, 64, 4), np.uint8), "HxW or HxWx3"),
    (np.zeros((64, 64, 3), np.float32), "RGB image must be uint8"),
    ([[0, 1]], "numpy array"),
])
def test_bad_images_raise_value_error(image, message):
    extractor = Extractor("A48", weights="random", device="cpu")
    with pytest.raises(ValueError, match=message):
        extractor(image)


def test_descriptors_unit_norm_and_deterministic():
    rng = np.random.default_rng(0)
    image = (rng.random((96, 128, 3)) * 255).astype(np.uint8)
    torch.manual_seed(1)
    first = Extractor("T64", weights="random", device="cpu")
    torch.manual_seed(1)
    second = Extractor("T64", weights="random", device="cpu")
    a, b = first(image), second(image)
    assert len(a) > 0
    np.testing.assert_allclose(np.linalg.norm(a.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    again = first(image)
    np.testing.assert_array_equal(a.descriptors, again.descriptors)


def test_gray_uint16_and_float_inputs_agree():
    rng = np.random.default_rng(1)
    gray8 = (rng.random((64, 96)) * 255).astype(np.uint8)
    extractor = Extractor("A48", weights="random", device="cpu")
    f8 = extractor(gray8)
    f16 = extractor(gray8.astype(np.uint16) * 257)
    ff = extractor(gray8.astype(np.float32) / 255.0)
    np.testing.assert_allclose(f8.descriptors, f16.descriptors, atol=1e-4)
    np.testing.assert_allclose(f8.descriptors, ff.descriptors, atol=1e-4)


def test_batched_entry_point_matches_single_images():
    rng = np.random.default_rng(2)
    images = [(rng.random((64, 96, 3)) * 255).astype(np.uint8) for _ in range(2)]
    extractor = Extractor("A48", weights="random", device="cpu", max_keypoints=50)
    batch = torch.stack([torch.from_numpy(i).permute(2, 0, 1).float() / 255 for i in images])
    batched = extractor.extract_tensor(batch)
    for image, (kps, _, desc) in zip(images, batched):
        single = extractor(image)
        np.testing.assert_allclose(single.keypoints, kps.numpy(), atol=1e-5)
        np.testing.assert_allclose(single.descriptors, desc.numpy(), atol=1e-5)


@pytest.mark.parametrize("predictor, sampler", [("single", "independent"), ("cross", "shared")])
def test_ablation_switches_build_and_run(predictor, sampler):
    extractor = Extractor("A48", weights="random", device="cpu", predictor=predictor,
                          sampler=sampler)
    features = extractor(np.full((64, 64), 128, np.uint8))
    assert features.descriptors.shape[1] == 48
    dcn = extractor.model.dcn.weight
    assert dcn.shape[1] == (4 if predictor == "single" else 12)
    assert dcn.shape[0] == (2 * 4 if sampler == "shared" else 6 * 4)


def test_cuda_without_gpu_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        Extractor("A48", weights="random", device="cuda")


@pytest.mark.parametrize("radius", [1, 2, 4])
def test_nms_window_max_equals_max_pool(radius):
    logits = torch.randn(2, 1, 37, 53)
    logits[0, 0, 5:9, 5:9] = 3.0  # a plateau: every pixel of it equals its window max
    pooled = torch.nn.functional.max_pool2d(logits, 2 * radius + 1, stride=1, padding=radius)
    from clidd_ros.model.postprocess import window_max

    assert torch.equal(window_max(logits, radius), pooled)
