"""Fused Triton kernels == the torch path.

Without CUDA (CI) the kernels run on CPU tensors under the Triton interpreter. Triton reads
TRITON_INTERPRET when it decorates kernels, its own library functions included, so this
module sets it before the first ``import triton`` of the process (pytest imports every test
module before running any test) and fails loudly if triton was imported earlier without it.
With CUDA (benchmarks/gpu.sh) the same tests run the compiled kernels on the GPU.
"""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn as nn

ON_GPU = torch.cuda.is_available() and os.environ.get("TRITON_INTERPRET", "0") != "1"
if not ON_GPU:
    _saved_interpret = os.environ.get("TRITON_INTERPRET")
    os.environ["TRITON_INTERPRET"] = "1"

triton = pytest.importorskip("triton")

from kernel_inputs import MAX_OFFSET, make_inputs  # noqa: E402
from triton.runtime.interpreter import InterpretedFunction  # noqa: E402

import clidd_ros.kernels.triton_ops as kernels  # noqa: E402
from clidd_ros.kernels import HeadWeights, describe, describe_torch  # noqa: E402
from clidd_ros.model.config import VARIANTS, get_config  # noqa: E402
from clidd_ros.model.network import build_model  # noqa: E402

if not ON_GPU:
    if _saved_interpret is None:
        del os.environ["TRITON_INTERPRET"]
    else:
        os.environ["TRITON_INTERPRET"] = _saved_interpret
    if not (kernels.INTERPRETED and isinstance(triton.language.zeros, InterpretedFunction)):
        raise RuntimeError("triton was imported before TRITON_INTERPRET=1 was set; run this "
                           "file first or export TRITON_INTERPRET=1 for the pytest run")

DEVICE = "cuda" if ON_GPU else "cpu"
TOL = 1e-4


@pytest.fixture(autouse=True)
def interpreter_env(monkeypatch):
    """describe(backend='triton') on CPU tensors needs the interpreter flag at call time."""
    if not ON_GPU:
        monkeypatch.setenv("TRITON_INTERPRET", "1")


def _tf32(x: np.ndarray) -> np.ndarray:
    """fp32 rounded to TF32's 10 mantissa bits, to nearest with ties away from zero (what
    the tensor cores' cvt.rna.tf32.f32 does)."""
    bits = np.ascontiguousarray(x, np.float32).view(np.uint32)
    return ((bits + np.uint32(0x1000)) & np.uint32(0xFFFFE000)).view(np.float32)


@pytest.fixture
def tensor_core_dots(monkeypatch):
    """Under the interpreter, fp32 tl.dot honours input_precision as the GPU does: "tf32"
    rounds both operands to TF32, "tf32x3" adds the two cross terms of the operands' TF32
    remainders (the interpreter alone computes exact fp32 whatever the setting)."""
    if ON_GPU:
        return
    from triton._C.libtriton import ir
    from triton.runtime import interpreter

    exact = interpreter.InterpreterBuilder.create_dot

    def create_dot(self, a, b, d, input_precision, max_num_imprecise_acc):
        if a.data.dtype != np.float32 or input_precision == ir.INPUT_PRECISION.IEEE:
            return exact(self, a, b, d, input_precision, max_num_imprecise_acc)
        a_hi, b_hi = _tf32(a.data), _tf32(b.data)
        product = np.matmul(a_hi, b_hi)
        if input_precision == ir.INPUT_PRECISION.TF32x3:
            a_lo, b_lo = _tf32(a.data - a_hi), _tf32(b.data - b_hi)
            product = np.matmul(a_hi, b_lo) + np.matmul(a_lo, b_hi) + product
        return interpreter.TensorHandle(product + d.data, d.dtype.scalar)

    monkeypatch.setattr(interpreter.InterpreterBuilder, "create_dot", create_dot)


def run_both(cfg, batch, count, blocks=None, precision=kernels.DEFAULT_PRECISION, **kwargs):
    """(fused, torch) descriptors; blocks and precision go to the fused kernels only."""
    inputs = make_inputs(cfg, batch, count, device=DEVICE)
    fused = kernels.describe_triton(*inputs, max_offset=MAX_OFFSET, blocks=blocks,
                                    precision=precision, **kwargs)
    reference = describe_torch(*inputs, max_offset=MAX_OFFSET, **kwargs)
    return fused, reference


def max_diff(a, b) -> float:
    return (a - b).abs().max().item() if a.numel() else 0.0


@pytest.mark.parametrize("count", [0, 1, 31, 32, 33])
@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_matches_torch(variant, batch, count):
    cfg = get_config(variant)
    fused, reference = run_both(cfg, batch, count)
    assert fused.shape == (batch, count, cfg.c_desc) and fused.dtype == torch.float32
    assert max_diff(fused, reference) <= TOL


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_matches_torch_1000_keypoints(variant):
    """1000 = 31 full blocks of 32 and a partial one (batch 2 is covered above: N = 33 spans
    two blocks per image; one image here keeps the interpreted run short)."""
    fused, reference = run_both(get_config(variant), 1, 1000)
    assert max_diff(fused, reference) <= TOL


@pytest.mark.parametrize("variant", ["A48", "T64", "M64"])
@pytest.mark.parametrize("overrides", [{"predictor": "single"}, {"sampler": "shared"},
                                       {"predictor": "single", "sampler": "shared"}],
                         ids=["single", "shared", "single-shared"])
def test_ablations(variant, overrides):
    fused, reference = run_both(get_config(variant, **overrides), 2, 33)
    assert max_diff(fused, reference) <= TOL


def test_unnormalised():
    fused, reference = run_both(get_config("S64"), 2, 45, normalize=False)
    assert max_diff(fused, reference) <= TOL * reference.abs().max().item()


def test_samples_outside_every_map_give_the_bias():
    """Offsets clamped to +max_offset push every sample off the maps: zeros, then the bias."""
    cfg = get_config("N64")
    features, keypoints, image, weights = make_inputs(cfg, 2, 40, device=DEVICE)
    weights = weights._replace(predictor_bias=torch.full_like(weights.predictor_bias, 1e4))
    fused = kernels.describe_triton(features, keypoints.clamp(0, 63), image, weights,
                                    max_offset=100.0, normalize=False)
    assert max_diff(fused, weights.aggregation_bias.expand_as(fused)) <= 1e-6


@pytest.mark.parametrize("variant", ["T64", "L64", "U128"])
def test_fp16_maps(variant):
    cfg = get_config(variant)
    inputs = list(make_inputs(cfg, 2, 70, dtype=torch.float16, device=DEVICE))
    fused = kernels.describe_triton(*inputs, max_offset=MAX_OFFSET)
    assert fused.dtype == torch.float32
    inputs[0] = [f.float() for f in inputs[0]]
    reference = describe_torch(*inputs, max_offset=MAX_OFFSET)
    assert max_diff(fused, reference) <= 5e-3


@pytest.mark.parametrize("variant", ["A48", "L64", "U128"])
def test_480x640_maps(variant):
    """The camera size the nodes run at (levels 240x320, 60x80, 15x20), border keypoints
    included: the row and column arithmetic of maps far larger than 64x64."""
    cfg = get_config(variant)
    inputs = make_inputs(cfg, 2, 70, image=(480, 640), device=DEVICE)
    fused = kernels.describe_triton(*inputs, max_offset=MAX_OFFSET)
    assert max_diff(fused, describe_torch(*inputs, max_offset=MAX_OFFSET)) <= TOL


def test_channels_last_maps():
    """Maps already NHWC in memory (what a channels-last backbone gives) are read in place."""
    cfg = get_config("T64")
    features, *rest = make_inputs(cfg, 2, 70, device=DEVICE)
    nhwc = [f.contiguous(memory_format=torch.channels_last) for f in features]
    assert all(not f.is_contiguous() for f in nhwc)
    fused = kernels.describe_triton(nhwc, *rest, max_offset=MAX_OFFSET)
    assert max_diff(fused, describe_torch(features, *rest, max_offset=MAX_OFFSET)) <= TOL


def test_large_batch_by_keypoints():
    """2 x 16,384 keypoints (row offsets computed in int64) on a synthetic head with 4
    channels a level and M = 2; under the interpreter in blocks of 1,024 keypoints (its cost
    is per program, so the run stays short), on a GPU as the autotuner chooses."""
    cfg = replace(get_config("A48"), m=2, c_desc=16)
    fused, reference = run_both(cfg, 2, 16384, blocks=None if ON_GPU else (1024, 2, 16, 4, 1))
    assert fused.shape == (2, 16384, 16)
    assert max_diff(fused, reference) <= TOL


def test_weights_changed_in_place_are_laid_out_again():
    """The kernels' weight layouts are cached per parameter version: a second call reuses
    them, a weight changed in place (an optimiser step) is laid out again."""
    cfg = get_config("A48")
    inputs = make_inputs(cfg, 1, 20, device=DEVICE)
    first = kernels.describe_triton(*inputs)
    cached = dict(kernels._LAYOUTS)
    assert torch.equal(kernels.describe_triton(*inputs), first)
    assert kernels._LAYOUTS.keys() == cached.keys()
    with torch.no_grad():
        inputs[3].aggregation_weight.mul_(-1.0)
        inputs[3].predictor_bias.add_(3.0)
    moved = kernels.describe_triton(*inputs)
    assert max_diff(moved, describe_torch(*inputs)) <= TOL
    assert max_diff(moved, first) > 0.1


def test_backward_is_marked_once_differentiable():
    """The backward is a torch recompute whose own graph is not kept: a second derivative is
    a clear error, not a silent zero."""
    cfg = get_config("A48")
    inputs = make_inputs(cfg, 1, 8, device=DEVICE)
    agg_w = inputs[3].aggregation_weight.requires_grad_(True)
    out = kernels.describe_triton(*inputs)
    (grad,) = torch.autograd.grad(out.square().sum(), [agg_w], create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        grad.sum().backward()


def test_dispatch_and_model():
    """describe(backend='triton') and the model's describe head route to the kernels."""
    model = build_model("A48").to(DEVICE).eval()
    image = torch.rand(2, 3, 64, 64, device=DEVICE)
    keypoints = make_inputs(model.config, 2, 50, device=DEVICE)[1]
    with torch.no_grad():
        nn.init.normal_(model.dcn.weight, std=1.0)
        levels = model.backbone(image)
        fused = model.describe(levels, keypoints, (64, 64), backend="triton")
        reference = model.describe(levels, keypoints, (64, 64), backend="torch")
    assert max_diff(fused, reference) <= TOL
    inputs = make_inputs(get_config("A48"), 1, 9, device=DEVICE)
    assert max_diff(describe(*inputs, backend="triton"), describe_torch(*inputs)) <= TOL


@pytest.mark.parametrize("variant", ["A48", "T64"])
def test_gradients(variant, monkeypatch):
    """Backward (chunked torch recompute) == torch autograd, chunk boundaries included."""
    monkeypatch.setattr(kernels, "DEFAULT_CHUNK", 16)
    cfg = get_config(variant)
    features, keypoints, image, weights = make_inputs(cfg, 2, 40, device=DEVICE)
    leaves = [*features, keypoints, *weights]  # maps, keypoints, weights and biases
    for t in leaves:
        t.requires_grad_(True)
    grad_out = torch.randn(2, 40, cfg.c_desc, device=DEVICE)
    grads = []
    for fn in (kernels.describe_triton, describe_torch):
        out = fn(features, keypoints, image, weights, max_offset=MAX_OFFSET)
        grads.append(torch.autograd.grad(out, leaves, grad_out))
    for fused, reference in zip(*grads, strict=True):
        torch.testing.assert_close(fused, reference, atol=1e-4, rtol=1e-4)


def test_backward_is_the_derivative_of_the_fused_forward():
    """For every input, <grad, v> from backward == the central difference of the Triton forward
    along a random v: the recompute differentiates what the kernels compute, not only what
    torch computes."""
    cfg = get_config("T64")
    features, keypoints, image, weights = make_inputs(cfg, 2, 40, device=DEVICE)
    leaves = [*features, keypoints, *weights]  # maps, keypoints, weights and biases
    gen = torch.Generator().manual_seed(5)
    grad_out = torch.randn(2, 40, cfg.c_desc, generator=gen).to(DEVICE)

    def loss(tensors):
        *maps, kp, pw, pb, aw, ab = tensors
        out = kernels.describe_triton(maps, kp, image, HeadWeights(pw, pb, aw, ab),
                                      max_offset=MAX_OFFSET)
        return (out.double() * grad_out).sum()

    variables = [t.clone().requires_grad_(True) for t in leaves]
    grads = torch.autograd.grad(loss(variables), variables)
    # Small enough that few bilinear taps cross a pixel edge (at 1e-3 the predictor weight's
    # difference is 30 % off, in float64 too), large enough over the fp32 forward's rounding
    # (about 0.03 in these differences).
    eps = 1e-4
    for index, (leaf, grad) in enumerate(zip(leaves, grads, strict=True)):
        direction = torch.randn(leaf.shape, generator=gen).to(DEVICE)

        def moved(sign, index=index, direction=direction):
            return [t + sign * eps * direction if k == index else t
                    for k, t in enumerate(leaves)]

        with torch.no_grad():
            numeric = (loss(moved(1)) - loss(moved(-1))).item() / (2 * eps)
        predicted = (grad.double() * direction).sum().item()
        assert numeric == pytest.approx(predicted, rel=5e-2, abs=5e-2), index


def _chunks(variant: str, blocks: kernels.Blocks) -> tuple[int, int]:
    """(channel chunks of the widest level, sample groups) the descriptor loops run for a
    configuration of the autotuner once clipped to the variant's shapes."""
    cfg = get_config(variant)
    clipped = kernels._descriptor_blocks(cfg.channels, cfg.m, blocks.block_k, blocks.block_m,
                                         blocks.block_c, blocks.num_warps)
    widest = max(range(3), key=lambda level: cfg.channels[level])
    return (triton.cdiv(cfg.channels[widest], clipped[f"BLOCK_C{widest + 1}"]),
            triton.cdiv(cfg.m, clipped["BLOCK_M"]))


GPU_CONFIGS = list(dict.fromkeys(kernels.DESCRIPTOR_CONFIGS + kernels.OFFSETS_CONFIGS))


@pytest.mark.parametrize("blocks", GPU_CONFIGS, ids=[
    "k{}-m{}-c{}-w{}-s{}".format(*blocks) for blocks in GPU_CONFIGS])
def test_gpu_block_configurations_and_precision_match_torch(blocks, tensor_core_dots):
    """Every configuration the GPU autotuner may pick, its warps and stages included (they
    reach the launch; the interpreter ignores them), with the GPU's tf32x3 products: L64's
    widest level (96 channels) takes several channel chunks and its 16 samples several groups,
    and 150 keypoints span several keypoint blocks with a partial last one."""
    chunks, groups = _chunks("L64", blocks)
    assert chunks >= 2 and groups >= 2, (chunks, groups)
    fused, reference = run_both(get_config("L64"), 2, 150, blocks=blocks, precision="tf32x3")
    assert max_diff(fused, reference) <= TOL


def test_tf32x3_products_are_needed_for_the_tolerance(tensor_core_dots):
    """The reason the GPU path pays for three passes: single TF32 products miss the 1e-4 bar
    that tf32x3 meets (and the emulation above is live). Measured with the emulation: 1.9e-4
    and 3e-7."""
    cfg = get_config("L64")
    errors = {precision: max_diff(*run_both(cfg, 2, 150, precision=precision))
              for precision in ("tf32", "tf32x3")}
    assert errors["tf32x3"] <= TOL < errors["tf32"], errors


def test_gradients_of_some_inputs_only():
    cfg = get_config("A48")
    features, keypoints, image, weights = make_inputs(cfg, 1, 20, device=DEVICE)
    agg_w = weights.aggregation_weight.requires_grad_(True)
    unbiased = weights._replace(predictor_bias=None, aggregation_bias=None)
    out = kernels.describe_triton(features, keypoints, image, unbiased, max_offset=MAX_OFFSET)
    (fused,) = torch.autograd.grad(out.sum(), [agg_w])
    out = describe_torch(features, keypoints, image, unbiased, max_offset=MAX_OFFSET)
    (reference,) = torch.autograd.grad(out.sum(), [agg_w])
    torch.testing.assert_close(fused, reference, atol=1e-4, rtol=1e-4)


def test_shape_errors():
    cfg = get_config("A48")
    features, keypoints, image, weights = make_inputs(cfg, 1, 5, device=DEVICE)
    pred_w, pred_b, agg_w, agg_b = weights

    def describe_with(**changed):
        return kernels.describe_triton(features, keypoints, image, weights._replace(**changed))

    with pytest.raises(ValueError, match="predictor_weight rows"):
        describe_with(predictor_weight=pred_w[:-2], predictor_bias=pred_b[:-2])
    with pytest.raises(ValueError, match="predictor_weight reads 5 channels"):
        describe_with(predictor_weight=pred_w[:, :5])
    with pytest.raises(ValueError, match="3 feature levels"):
        kernels.describe_triton(features[:2], keypoints, image, weights)
    with pytest.raises(TypeError, match="float32 or float16"):
        kernels.describe_triton([f.double() for f in features], keypoints, image, weights)
    # A bias shorter than its weight's rows would be read out of bounds by the kernels.
    with pytest.raises(ValueError, match=r"predictor_bias must have shape \(24,\), got \(23,\)"):
        describe_with(predictor_bias=pred_b[:-1])
    with pytest.raises(ValueError, match=r"aggregation_bias must have shape \(48,\)"):
        describe_with(aggregation_bias=agg_b[:5])
    empty = [features[0], features[1], features[2][:, :, :0]]
    with pytest.raises(ValueError, match="level 3 is empty"):
        kernels.describe_triton(empty, keypoints, image, weights)
    with pytest.raises(ValueError, match="image_size must be"):
        kernels.describe_triton(features, keypoints, (0, 64), weights)
    with pytest.raises(ValueError, match="aggregation_weight is on meta"):
        describe_with(aggregation_weight=agg_w.to("meta"))


class _FailingLaunch:
    """A kernel whose launch raises, as a GPU that cannot run it does."""

    def __getitem__(self, grid):
        def launch(*args, **kwargs):
            raise RuntimeError("CUDA error: an illegal memory access was encountered")
        return launch


def _extractor(backend):
    from clidd_ros.extractor import Extractor
    torch.manual_seed(3)
    return Extractor("A48", weights="random", device=DEVICE, backend=backend)


def _image():
    gen = np.random.default_rng(4)
    return (gen.random((96, 128)) * 255).astype(np.uint8)


def test_self_test_falls_back_to_torch_on_a_mismatch(monkeypatch, caplog):
    """Kernels fed a wrong weight layout (what a layout bug does) compute wrong descriptors:
    the start-up self-test catches it, logs it once, keeps it in kernel_fallback (the node's
    /diagnostics), and every description comes from torch."""
    relaid = kernels._relaid
    monkeypatch.setattr(kernels, "_relaid",
                        lambda tensor, layout, make: relaid(tensor, layout, make).flip(0))
    extractor = _extractor("triton")
    with caplog.at_level("WARNING", logger="clidd_ros.extractor"):
        extractor.warm_up(64)
        features = extractor(_image())
        extractor(_image())
    assert extractor.backend == "torch"
    assert extractor.kernel_fallback.startswith("the fused kernels disagree with torch: max "
                                                "|difference|")
    assert [r.getMessage() for r in caplog.records] == [
        f"clidd_ros: backend triton on {DEVICE}: {extractor.kernel_fallback}"]
    reference = _extractor("torch")(_image())
    assert len(features) > 0
    np.testing.assert_array_equal(features.descriptors, reference.descriptors)


def test_self_test_falls_back_to_torch_when_a_launch_fails(monkeypatch, caplog):
    monkeypatch.setattr(kernels, "_descriptor_kernel", _FailingLaunch())
    monkeypatch.setattr(kernels, "_descriptor_tuned", _FailingLaunch())
    extractor = _extractor("triton")
    with caplog.at_level("WARNING", logger="clidd_ros.extractor"):
        features = extractor(_image())
    assert extractor.backend == "torch" and len(features) > 0
    assert extractor.kernel_fallback == (
        "the fused kernels failed to run: RuntimeError: CUDA error: an illegal memory access "
        "was encountered; describing with torch instead")
    assert len(caplog.records) == 1


def test_self_test_passes_for_sound_kernels(caplog):
    extractor = _extractor("triton")
    with caplog.at_level("WARNING", logger="clidd_ros.extractor"):
        features = extractor(_image())
    assert extractor.backend == "triton" and extractor.kernel_fallback is None
    assert not caplog.records
    reference = _extractor("torch")(_image())
    np.testing.assert_allclose(features.descriptors, reference.descriptors, atol=TOL)


def test_node_diagnostics_report_the_fallback(ros_domain_id, monkeypatch):
    """A real extractor node with backend triton whose kernel launch fails: it starts, says
    backend torch and the reason on /diagnostics, and keeps publishing features."""
    from test_nodes import (
        DiagnosticArray,
        Image,
        Parameter,
        PointCloud2,
        Ros,
        extractor,
        image_msg,
        publish_until,
        scene,
        wait_for_diagnostics,
    )
    monkeypatch.setattr(kernels, "_descriptor_kernel", _FailingLaunch())
    monkeypatch.setattr(kernels, "_descriptor_tuned", _FailingLaunch())
    ros = Ros(ros_domain_id)
    try:
        diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
        features = ros.collect(PointCloud2, "features")
        extractor(ros, Parameter("backend", value="triton"),
                  Parameter("diagnostics_period", value=0.2))
        publish_until(ros.publisher(Image, "image"), image_msg(scene(96, 128), "mono8"),
                      features)
        values = wait_for_diagnostics(diagnostics, "extractor",
                                      lambda v: "kernel_fallback" in v)
        assert values["backend"] == "torch"
        assert values["kernel_fallback"].startswith(
            "the fused kernels failed to run: RuntimeError: CUDA error")
    finally:
        ros.close()


def test_self_test_tunes_for_the_keypoint_budget_first(monkeypatch):
    """On a GPU the self-test's first call describes the extractor's max_keypoints on maps of
    a 480x640 image: the autotuner (keyed on the shapes and switches, never on N) picks its
    configurations there, so live frames of any keypoint count re-tune nothing."""
    assert not {"n", "count"} & set(kernels._descriptor_tuned.keys + kernels._offsets_tuned.keys)
    assert {"HAS_BIAS", "NORMALIZE", "PRECISION"} <= set(kernels._descriptor_tuned.keys)
    calls = []

    def describe(backend, levels, keypoints, size):
        calls.append((backend, [tuple(level.shape) for level in levels], keypoints.shape[1],
                      size))
        return torch.zeros(1, keypoints.shape[1], 48)

    monkeypatch.setattr(kernels, "INTERPRETED", False)  # what a GPU process has
    assert kernels.self_test(describe, (4, 4, 4), torch.device("cpu"), 2000) is None
    assert calls == [("triton", [(1, 4, 240, 320), (1, 4, 60, 80), (1, 4, 15, 20)], 2000,
                      (480, 640)),
                     ("triton", [(1, 4, 32, 32), (1, 4, 8, 8), (1, 4, 2, 2)], 40, (64, 64)),
                     ("torch", [(1, 4, 32, 32), (1, 4, 8, 8), (1, 4, 2, 2)], 40, (64, 64))]
