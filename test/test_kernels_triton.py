"""Fused Triton kernels == the torch path.

Without CUDA (CI) the kernels run on CPU tensors under the Triton interpreter. Triton reads
TRITON_INTERPRET when it decorates kernels, its own library functions included, so this
module sets it before the first ``import triton`` of the process (pytest imports every test
module before running any test) and fails loudly if triton was imported earlier without it.
With CUDA (benchmarks/gpu.sh) the same tests run the compiled kernels on the GPU.
"""
from __future__ import annotations

import os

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
from clidd_ros.kernels import describe, describe_torch  # noqa: E402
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


def run_both(cfg, batch, count, **kwargs):
    inputs = make_inputs(cfg, batch, count, device=DEVICE)
    fused = kernels.describe_triton(*inputs, max_offset=MAX_OFFSET, **kwargs)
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
    features, keypoints, image, pred_w, pred_b, agg_w, agg_b = make_inputs(cfg, 2, 40,
                                                                           device=DEVICE)
    pred_b = torch.full_like(pred_b, 1e4)
    fused = kernels.describe_triton(features, keypoints.clamp(0, 63), image, pred_w, pred_b,
                                    agg_w, agg_b, max_offset=100.0, normalize=False)
    assert max_diff(fused, agg_b.expand_as(fused)) <= 1e-6


def test_fp16_maps():
    cfg = get_config("T64")
    inputs = list(make_inputs(cfg, 2, 70, dtype=torch.float16, device=DEVICE))
    fused = kernels.describe_triton(*inputs, max_offset=MAX_OFFSET)
    assert fused.dtype == torch.float32
    inputs[0] = [f.float() for f in inputs[0]]
    reference = describe_torch(*inputs, max_offset=MAX_OFFSET)
    assert max_diff(fused, reference) <= 5e-3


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
    features, *rest = make_inputs(cfg, 2, 40, device=DEVICE)
    leaves = [*features, *rest[:1]] + rest[2:]  # maps, keypoints, weights and biases
    for t in leaves:
        t.requires_grad_(True)
    keypoints, image, pred_w, pred_b, agg_w, agg_b = rest
    grad_out = torch.randn(2, 40, cfg.c_desc, device=DEVICE)
    grads = []
    for fn in (kernels.describe_triton, describe_torch):
        out = fn(features, keypoints, image, pred_w, pred_b, agg_w, agg_b, max_offset=MAX_OFFSET)
        grads.append(torch.autograd.grad(out, leaves, grad_out))
    for fused, reference in zip(*grads, strict=True):
        torch.testing.assert_close(fused, reference, atol=1e-4, rtol=1e-4)


def test_gradients_of_some_inputs_only():
    cfg = get_config("A48")
    features, keypoints, image, pred_w, pred_b, agg_w, agg_b = make_inputs(cfg, 1, 20,
                                                                           device=DEVICE)
    agg_w.requires_grad_(True)
    out = kernels.describe_triton(features, keypoints, image, pred_w, None, agg_w, None,
                                  max_offset=MAX_OFFSET)
    (fused,) = torch.autograd.grad(out.sum(), [agg_w])
    out = describe_torch(features, keypoints, image, pred_w, None, agg_w, None,
                         max_offset=MAX_OFFSET)
    (reference,) = torch.autograd.grad(out.sum(), [agg_w])
    torch.testing.assert_close(fused, reference, atol=1e-4, rtol=1e-4)


def test_shape_errors():
    cfg = get_config("A48")
    features, keypoints, image, pred_w, pred_b, agg_w, agg_b = make_inputs(cfg, 1, 5,
                                                                           device=DEVICE)
    with pytest.raises(ValueError, match="predictor_weight rows"):
        kernels.describe_triton(features, keypoints, image, pred_w[:-2], pred_b[:-2], agg_w,
                                agg_b)
    with pytest.raises(ValueError, match="predictor_weight reads 5 channels"):
        kernels.describe_triton(features, keypoints, image, pred_w[:, :5], pred_b, agg_w,
                                agg_b)
    with pytest.raises(ValueError, match="3 feature levels"):
        kernels.describe_triton(features[:2], keypoints, image, pred_w, pred_b, agg_w, agg_b)
    with pytest.raises(TypeError, match="float32 or float16"):
        kernels.describe_triton([f.double() for f in features], keypoints, image, pred_w,
                                pred_b, agg_w, agg_b)
