"""Fused Triton implementation of the CLIDD description head (paper Sec. 3.3).

Two launches per call, whatever the variant:

1. ``_offsets_kernel``: for a block of keypoints, one bilinear sample per predictor level at
   the keypoint, projected on chip to the ``S * M * 2`` offsets (bias, clamp); the only
   intermediate the kernels write to global memory is this (B, N, S*M*2) offsets tensor.
2. ``_descriptor_kernel``: for a block of keypoints, the 3*M deformable samples of every
   level, each (keypoints x channels) tile multiplied at once by its slice of the aggregation
   weight and accumulated in registers (the layer-wise partial products), then bias and the
   optional L2 normalisation; only the (B, N, C_desc) descriptors are stored.

No (N, C_sum * M) sample tensor and no per-level partial descriptor ever reaches global
memory. Before the launches the wrapper makes copies, freed when the call returns: the three
feature maps in NHWC (skipped for maps already channels-last; U128 at 480x640 in fp32:
3,148,800 values = 12.6 MB), the predictor weight transposed (C_in, P) and the aggregation
weight as (M, C_sum, D) (U128: 0.3 MB and 6.8 MB, 3.4 MB in fp16). Feature maps are fp32
or fp16; samples and accumulation are fp32, fp32 products use 3xTF32 (about fp32 accuracy),
fp16 maps use fp16 products with fp32 accumulation; the output is fp32. Semantics are those of
:mod:`.torch_ops`, including the ablations (single-level predictor, shared sampler).
Backward recomputes the chunked torch path chunk by chunk (:class:`_DescribeTriton`), so
training memory stays bounded too.

Under ``TRITON_INTERPRET=1`` (read when this module is imported) the kernels run on CPU
tensors with one block configuration unless ``blocks`` is given; that is how CI proves
equality with the torch path, the GPU's block configurations included.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import triton
import triton.language as tl

from . import interpreter_mode
from .torch_ops import DEFAULT_CHUNK, describe_torch

LEVELS = 3
# Fixed when the kernels are decorated (import time), as Triton itself does.
INTERPRETED = interpreter_mode()
# fp32 products on GPU: three TF32 tensor-core passes (about fp32 accuracy, the 1e-4 bar);
# the interpreter computes exact fp32 products whatever the setting (tests can emulate TF32).
DEFAULT_PRECISION = "ieee" if INTERPRETED else "tf32x3"


@triton.jit
def _corners(px, py, scale_x, scale_y, batch, height, width, channels):
    """Bilinear taps of one level at input-pixel positions (pixel centres at integers,
    align_corners=False, zeros outside): four NHWC element offsets of channel 0, always
    inside the map, and four weights that are zero for taps outside it."""
    ix = (((px + 0.5) * scale_x - 1.0 + 1.0) * width - 1.0) * 0.5
    iy = (((py + 0.5) * scale_y - 1.0 + 1.0) * height - 1.0) * 0.5
    # Beyond one pixel outside the map every tap is zero anyway; clamping keeps the integer
    # conversion in range for far-away points.
    ix = tl.minimum(tl.maximum(ix, -2.0), width + 1.0)
    iy = tl.minimum(tl.maximum(iy, -2.0), height + 1.0)
    x0f = tl.floor(ix)
    y0f = tl.floor(iy)
    wx1 = ix - x0f
    wy1 = iy - y0f
    x0 = x0f.to(tl.int32)
    y0 = y0f.to(tl.int32)
    wx0 = tl.where((x0 >= 0) & (x0 < width), 1.0 - wx1, 0.0)
    wx1 = tl.where((x0 >= -1) & (x0 < width - 1), wx1, 0.0)
    wy0 = tl.where((y0 >= 0) & (y0 < height), 1.0 - wy1, 0.0)
    wy1 = tl.where((y0 >= -1) & (y0 < height - 1), wy1, 0.0)
    x1 = tl.minimum(tl.maximum(x0 + 1, 0), width - 1)
    x0 = tl.minimum(tl.maximum(x0, 0), width - 1)
    y1 = tl.minimum(tl.maximum(y0 + 1, 0), height - 1)
    y0 = tl.minimum(tl.maximum(y0, 0), height - 1)
    row0 = (batch * height + y0).to(tl.int64) * width
    row1 = (batch * height + y1).to(tl.int64) * width
    return ((row0 + x0) * channels, (row0 + x1) * channels, (row1 + x0) * channels,
            (row1 + x1) * channels, wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1)


@triton.jit
def _bilinear_tile(base, chans, channels, p00, p01, p10, p11, w00, w01, w10, w11):
    """Bilinear samples (BLOCK_K, S, BLOCK_C) in fp32 of an NHWC map, for (BLOCK_K, S) taps
    from _corners and the channel indices ``chans``."""
    c = chans[None, None, :]
    mask = c < channels
    tile = tl.load(base + p00[:, :, None] + c, mask=mask, other=0.0).to(tl.float32) \
        * w00[:, :, None]
    tile += tl.load(base + p01[:, :, None] + c, mask=mask, other=0.0).to(tl.float32) \
        * w01[:, :, None]
    tile += tl.load(base + p10[:, :, None] + c, mask=mask, other=0.0).to(tl.float32) \
        * w10[:, :, None]
    tile += tl.load(base + p11[:, :, None] + c, mask=mask, other=0.0).to(tl.float32) \
        * w11[:, :, None]
    return tile


@triton.jit
def _predict_level(acc, feat, batch, height, width, kx, ky, scale_x, scale_y,
                   w_ptr, chan_start, p_count,
                   C: tl.constexpr, P_PAD: tl.constexpr, BLOCK_K: tl.constexpr,
                   BLOCK_C: tl.constexpr, PRECISION: tl.constexpr):
    """acc (BLOCK_K, P_PAD) += point samples of one level @ its predictor weight slice."""
    p00, p01, p10, p11, w00, w01, w10, w11 = _corners(
        kx[:, None], ky[:, None], scale_x, scale_y, batch, height, width, C)
    outs = tl.arange(0, P_PAD)
    for c0 in range(0, C, BLOCK_C):
        chans = c0 + tl.arange(0, BLOCK_C)
        tile = _bilinear_tile(feat, chans, C, p00, p01, p10, p11, w00, w01, w10, w11)
        w_mask = (chans < C)[:, None] & (outs < p_count)[None, :]
        w = tl.load(w_ptr + (chan_start + chans)[:, None] * p_count + outs[None, :],
                    mask=w_mask, other=0.0)
        acc += tl.dot(tl.reshape(tile, (BLOCK_K, BLOCK_C)), w, input_precision=PRECISION)
    return acc


@triton.jit
def _offsets_kernel(f1, f2, f3, h1, w1, h2, w2, h3, w3, kp_ptr, w_ptr, b_ptr, out_ptr,
                    n, n_bucket, p_count, scale_x, scale_y, max_offset,
                    C1: tl.constexpr, C2: tl.constexpr, C3: tl.constexpr,
                    PRED_LEVELS: tl.constexpr, HAS_BIAS: tl.constexpr, P_PAD: tl.constexpr,
                    PRECISION: tl.constexpr, BLOCK_K: tl.constexpr, BLOCK_C: tl.constexpr):
    """Clamped offsets (B, N, P) for a block of keypoints; w_ptr: the (C_in, P) transposed
    predictor weight. n_bucket (log2 of N, clipped) only keys the autotuner."""
    pid = tl.program_id(0)
    batch = tl.program_id(1)
    ks = pid * BLOCK_K + tl.arange(0, BLOCK_K)
    row_mask = ks < n
    rows = (batch * n + ks).to(tl.int64)
    kx = tl.load(kp_ptr + rows * 2, mask=row_mask, other=0.0)
    ky = tl.load(kp_ptr + rows * 2 + 1, mask=row_mask, other=0.0)
    acc = tl.zeros((BLOCK_K, P_PAD), dtype=tl.float32)
    acc = _predict_level(acc, f1, batch, h1, w1, kx, ky, scale_x, scale_y,
                         w_ptr, 0, p_count, C1, P_PAD, BLOCK_K, BLOCK_C, PRECISION)
    if PRED_LEVELS >= 2:
        acc = _predict_level(acc, f2, batch, h2, w2, kx, ky, scale_x, scale_y,
                             w_ptr, C1, p_count, C2, P_PAD, BLOCK_K, BLOCK_C, PRECISION)
    if PRED_LEVELS >= 3:
        acc = _predict_level(acc, f3, batch, h3, w3, kx, ky, scale_x, scale_y,
                             w_ptr, C1 + C2, p_count, C3, P_PAD, BLOCK_K, BLOCK_C,
                             PRECISION)
    outs = tl.arange(0, P_PAD)
    out_mask = outs < p_count
    if HAS_BIAS:
        acc += tl.load(b_ptr + outs, mask=out_mask, other=0.0)[None, :]
    acc = tl.minimum(tl.maximum(acc, -max_offset), max_offset)
    tl.store(out_ptr + rows[:, None] * p_count + outs[None, :], acc,
             mask=row_mask[:, None] & out_mask[None, :])


@triton.jit
def _aggregate_level(acc, feat, batch, height, width, kx, ky, scale_x, scale_y,
                     off_rows, row_mask, off_set, w_ptr, chan_start, c_sum, d_count,
                     C: tl.constexpr, M: tl.constexpr, D_PAD: tl.constexpr,
                     BLOCK_K: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr,
                     PRECISION: tl.constexpr):
    """acc (BLOCK_K, D_PAD) += the level's M samples @ their aggregation weight slices.

    BLOCK_M samples at a time: their (BLOCK_K, BLOCK_M * BLOCK_C) tile meets the matching
    (BLOCK_M * BLOCK_C, D) rows of the (M, C_sum, D) weight in one product. off_rows points
    at the keypoint block's rows of the offsets tensor.
    """
    outs = tl.arange(0, D_PAD)
    samples = tl.arange(0, BLOCK_M)
    flat = tl.arange(0, BLOCK_M * BLOCK_C)
    flat_m = flat // BLOCK_C
    flat_c = flat % BLOCK_C
    for m0 in range(0, M, BLOCK_M):
        ms = m0 + samples
        col = ((off_set * M + ms) * 2)[None, :]
        off_mask = row_mask[:, None] & (ms < M)[None, :]
        ox = tl.load(off_rows[:, None] + col, mask=off_mask, other=0.0)
        oy = tl.load(off_rows[:, None] + col + 1, mask=off_mask, other=0.0)
        p00, p01, p10, p11, w00, w01, w10, w11 = _corners(
            kx[:, None] + ox, ky[:, None] + oy, scale_x, scale_y, batch, height, width, C)
        for c0 in range(0, C, BLOCK_C):
            chans = c0 + tl.arange(0, BLOCK_C)
            tile = _bilinear_tile(feat, chans, C, p00, p01, p10, p11, w00, w01, w10, w11)
            w_rows = ((m0 + flat_m) * c_sum + chan_start + c0 + flat_c)[:, None] * d_count
            w_mask = ((c0 + flat_c < C) & (m0 + flat_m < M))[:, None] \
                & (outs < d_count)[None, :]
            w = tl.load(w_ptr + w_rows + outs[None, :], mask=w_mask, other=0.0)
            tile = tl.reshape(tile, (BLOCK_K, BLOCK_M * BLOCK_C))
            acc += tl.dot(tile.to(w.dtype), w, input_precision=PRECISION)
    return acc


@triton.jit
def _descriptor_kernel(f1, f2, f3, h1, w1, h2, w2, h3, w3, kp_ptr, off_ptr, w_ptr, b_ptr,
                       out_ptr, n, n_bucket, p_count, c_sum, d_count, scale_x, scale_y,
                       C1: tl.constexpr, C2: tl.constexpr, C3: tl.constexpr, M: tl.constexpr,
                       SHARED: tl.constexpr, HAS_BIAS: tl.constexpr, NORMALIZE: tl.constexpr,
                       D_PAD: tl.constexpr, PRECISION: tl.constexpr, BLOCK_K: tl.constexpr,
                       BLOCK_M: tl.constexpr, BLOCK_C1: tl.constexpr, BLOCK_C2: tl.constexpr,
                       BLOCK_C3: tl.constexpr):
    """Descriptors (B, N, D) fp32 for a block of keypoints, from the offsets of kernel 1;
    w_ptr: the (M, C_sum, D) aggregation weight (fp16 for fp16 maps). n_bucket only keys the
    autotuner."""
    pid = tl.program_id(0)
    batch = tl.program_id(1)
    ks = pid * BLOCK_K + tl.arange(0, BLOCK_K)
    row_mask = ks < n
    rows = (batch * n + ks).to(tl.int64)
    kx = tl.load(kp_ptr + rows * 2, mask=row_mask, other=0.0)
    ky = tl.load(kp_ptr + rows * 2 + 1, mask=row_mask, other=0.0)
    offs = off_ptr + rows * p_count
    acc = tl.zeros((BLOCK_K, D_PAD), dtype=tl.float32)
    acc = _aggregate_level(acc, f1, batch, h1, w1, kx, ky, scale_x, scale_y, offs, row_mask,
                           0, w_ptr, 0, c_sum, d_count, C1, M, D_PAD, BLOCK_K, BLOCK_M,
                           BLOCK_C1, PRECISION)
    acc = _aggregate_level(acc, f2, batch, h2, w2, kx, ky, scale_x, scale_y, offs, row_mask,
                           0 if SHARED else 1, w_ptr, C1, c_sum, d_count, C2, M, D_PAD,
                           BLOCK_K, BLOCK_M, BLOCK_C2, PRECISION)
    acc = _aggregate_level(acc, f3, batch, h3, w3, kx, ky, scale_x, scale_y, offs, row_mask,
                           0 if SHARED else 2, w_ptr, C1 + C2, c_sum, d_count, C3, M, D_PAD,
                           BLOCK_K, BLOCK_M, BLOCK_C3, PRECISION)
    outs = tl.arange(0, D_PAD)
    out_mask = outs < d_count
    if HAS_BIAS:
        acc += tl.load(b_ptr + outs, mask=out_mask, other=0.0)[None, :]
    if NORMALIZE:
        norm = tl.sqrt(tl.sum(acc * acc, axis=1))
        acc = acc / tl.maximum(norm, 1e-12)[:, None]
    tl.store(out_ptr + rows[:, None] * d_count + outs[None, :], acc,
             mask=row_mask[:, None] & out_mask[None, :])


def _offsets_blocks(channels: Sequence[int], block_k: int, block_c: int) -> dict[str, int]:
    """Predictor block sizes: channel chunks no wider than the widest level (>= 16 for dot)."""
    return {"BLOCK_K": block_k, "BLOCK_C": min(block_c, _pad(max(channels)))}


def _descriptor_blocks(channels: Sequence[int], m: int, block_k: int, block_m: int,
                       block_c: int) -> dict[str, int]:
    """Descriptor block sizes: per-level channel chunks clipped to the level's width, with
    BLOCK_M * BLOCK_C >= 16 (the smallest tl.dot reduction)."""
    block_m = min(block_m, triton.next_power_of_2(m))
    blocks = {"BLOCK_K": block_k, "BLOCK_M": block_m}
    for level, width in enumerate(channels, 1):
        chunk = min(block_c, triton.next_power_of_2(width))
        blocks[f"BLOCK_C{level}"] = max(chunk, 16 // block_m)
    return blocks


def _clip_configs(configs, blocks):
    """early_config_prune: clip every config's blocks to the shapes, drop duplicates."""
    clipped = {}
    for cfg in configs:
        kwargs = blocks(cfg.kwargs)
        clipped.setdefault((tuple(sorted(kwargs.items())), cfg.num_warps),
                           triton.Config(kwargs, num_warps=cfg.num_warps,
                                         num_stages=cfg.num_stages))
    return list(clipped.values())


def _prune_offsets(configs, named_args, **kwargs):
    channels = (kwargs["C1"], kwargs["C2"], kwargs["C3"])
    return _clip_configs(configs, lambda c: _offsets_blocks(channels, c["BLOCK_K"],
                                                            c["BLOCK_C"]))


def _prune_descriptors(configs, named_args, **kwargs):
    channels = (kwargs["C1"], kwargs["C2"], kwargs["C3"])
    return _clip_configs(configs, lambda c: _descriptor_blocks(
        channels, kwargs["M"], c["BLOCK_K"], c["BLOCK_M"], c["BLOCK_C"]))


_offsets_tuned = triton.autotune(
    configs=[triton.Config({"BLOCK_K": bk, "BLOCK_C": bc}, num_warps=warps)
             for bk, bc, warps in ((16, 32, 2), (32, 32, 4), (32, 64, 4), (64, 64, 4),
                                   (64, 32, 8))],
    key=["C1", "C2", "C3", "PRED_LEVELS", "P_PAD", "n_bucket"],
    prune_configs_by={"early_config_prune": _prune_offsets},
)(_offsets_kernel)

_descriptor_tuned = triton.autotune(
    configs=[triton.Config({"BLOCK_K": bk, "BLOCK_M": bm, "BLOCK_C": bc}, num_warps=warps)
             for bk, bm, bc, warps in ((16, 2, 32, 2), (32, 2, 32, 4), (32, 4, 16, 4),
                                       (32, 4, 32, 4), (64, 2, 32, 4), (64, 4, 32, 8),
                                       (64, 2, 64, 8), (128, 2, 32, 8))],
    key=["C1", "C2", "C3", "M", "SHARED", "D_PAD", "n_bucket"],
    prune_configs_by={"early_config_prune": _prune_descriptors},
)(_descriptor_kernel)

# Under the interpreter the cost is per operation, not per element: one fixed configuration
# with every sample and every channel of a level in one tile keeps CI runs short.
_INTERPRET_BLOCK_K = 32
WHOLE_LEVEL = 1 << 30  # a block_c that the clipping turns into the level's width


def _pad(value: int) -> int:
    """Power-of-two block dimension, at least 16 (the smallest tl.dot operand)."""
    return max(16, triton.next_power_of_2(value))


def _check(features, keypoints, predictor_weight, aggregation_weight) -> tuple[int, int]:
    """Validate shapes; returns (offset sets, predictor levels)."""
    if len(features) != LEVELS:
        raise ValueError(f"the Triton kernel takes {LEVELS} feature levels, got {len(features)}")
    if keypoints.ndim != 3 or keypoints.shape[-1] != 2:
        raise ValueError(f"keypoints must be (B, N, 2), got {tuple(keypoints.shape)}")
    batch = keypoints.shape[0]
    for level, feature in enumerate(features, 1):
        if feature.ndim != 4 or feature.shape[0] != batch:
            raise ValueError(f"level {level} must be (B={batch}, C, H, W), "
                             f"got {tuple(feature.shape)}")
        if feature.dtype not in (torch.float32, torch.float16):
            raise TypeError(f"feature maps must be float32 or float16, got {feature.dtype}")
        if feature.device != keypoints.device:
            raise ValueError("feature maps and keypoints must be on the same device")
    if len({feature.dtype for feature in features}) != 1:
        raise TypeError("all feature levels must share one dtype")
    channels = [feature.shape[1] for feature in features]
    c_desc, c_sum, m = aggregation_weight.shape
    if c_sum != sum(channels):
        raise ValueError(f"aggregation_weight has C_sum={c_sum}, levels have {channels}")
    rows, c_in = predictor_weight.shape
    sets, rest = divmod(rows, 2 * m)
    if rest or sets not in (1, LEVELS):
        raise ValueError(f"predictor_weight rows must be 2*M or {LEVELS}*2*M (M={m}), got {rows}")
    prefix = [sum(channels[:i + 1]) for i in range(LEVELS)]
    if c_in not in prefix:
        raise ValueError(f"predictor_weight reads {c_in} channels; expected one of {prefix} "
                         "(level 1, levels 1-2 or all levels)")
    return sets, prefix.index(c_in) + 1


def _forward(features, keypoints, image_size, predictor_weight, predictor_bias,
             aggregation_weight, aggregation_bias, max_offset, normalize, blocks,
             precision) -> torch.Tensor:
    sets, pred_levels = _check(features, keypoints, predictor_weight, aggregation_weight)
    batch, count, _ = keypoints.shape
    c_desc, c_sum, m = aggregation_weight.shape
    device = keypoints.device
    out = torch.empty(batch, count, c_desc, device=device, dtype=torch.float32)
    if count == 0:
        return out
    half = features[0].dtype == torch.float16
    maps = [f.detach().permute(0, 2, 3, 1).contiguous() for f in features]  # NHWC
    kp = keypoints.detach().to(torch.float32).contiguous()
    p_count = predictor_weight.shape[0]
    pred_w = predictor_weight.detach().to(torch.float32).t().contiguous()  # (C_in, P)
    agg_w = aggregation_weight.detach().permute(2, 1, 0).contiguous()  # (M, C_sum, D)
    agg_w = agg_w.to(torch.float16 if half else torch.float32)
    pred_b = (predictor_bias.detach().to(torch.float32).contiguous()
              if predictor_bias is not None else pred_w)
    agg_b = (aggregation_bias.detach().to(torch.float32).contiguous()
             if aggregation_bias is not None else out)
    offsets = torch.empty(batch, count, p_count, device=device, dtype=torch.float32)
    height, width = image_size
    sizes = [dim for f in features for dim in f.shape[2:]]
    channels = [f.shape[1] for f in features]
    shape = dict(C1=channels[0], C2=channels[1], C3=channels[2])
    n_bucket = min(max(count.bit_length(), 8), 15)
    offsets_args = (*maps, *sizes, kp, pred_w, pred_b, offsets, count, n_bucket, p_count,
                    2.0 / width, 2.0 / height, float(max_offset))
    offsets_meta = dict(PRED_LEVELS=pred_levels, HAS_BIAS=predictor_bias is not None,
                        P_PAD=_pad(p_count), PRECISION=precision, **shape)
    descriptor_args = (*maps, *sizes, kp, offsets, agg_w, agg_b, out, count, n_bucket, p_count,
                       c_sum, c_desc, 2.0 / width, 2.0 / height)
    descriptor_meta = dict(M=m, SHARED=sets == 1, HAS_BIAS=aggregation_bias is not None,
                           NORMALIZE=normalize, D_PAD=_pad(c_desc), PRECISION=precision,
                           **shape)
    if blocks is not None or INTERPRETED:
        block_k, block_m, block_c = blocks or (_INTERPRET_BLOCK_K, m, WHOLE_LEVEL)
        grid = (triton.cdiv(count, block_k), batch)
        _offsets_kernel[grid](*offsets_args, **offsets_meta,
                              **_offsets_blocks(channels, block_k, block_c))
        _descriptor_kernel[grid](*descriptor_args, **descriptor_meta,
                                 **_descriptor_blocks(channels, m, block_k, block_m, block_c))
    else:
        grid = lambda meta: (triton.cdiv(count, meta["BLOCK_K"]), batch)
        _offsets_tuned[grid](*offsets_args, **offsets_meta)
        _descriptor_tuned[grid](*descriptor_args, **descriptor_meta)
    return out


class _DescribeTriton(torch.autograd.Function):
    """Triton forward; backward recomputes the torch path chunk by chunk (bounded memory)."""

    @staticmethod
    def forward(ctx, image_size, max_offset, normalize, blocks, precision, keypoints,
                predictor_weight, predictor_bias, aggregation_weight, aggregation_bias,
                *features):
        ctx.settings = (image_size, max_offset, normalize)
        ctx.save_for_backward(keypoints, predictor_weight, predictor_bias, aggregation_weight,
                              aggregation_bias, *features)
        return _forward(features, keypoints, image_size, predictor_weight, predictor_bias,
                        aggregation_weight, aggregation_bias, max_offset, normalize, blocks,
                        precision)

    @staticmethod
    def backward(ctx, grad_out):
        image_size, max_offset, normalize = ctx.settings
        keypoints, *originals = ctx.saved_tensors
        needs_kp, wanted = ctx.needs_input_grad[5], ctx.needs_input_grad[6:]
        # fp32 recompute (grid_sample wants one dtype); gradients go back in the input dtypes.
        leaves = [t.detach().to(torch.float32).requires_grad_(need) if t is not None else None
                  for t, need in zip(originals, wanted, strict=True)]
        trainable = [t for t in leaves if t is not None and t.requires_grad]
        sums = [torch.zeros_like(t) for t in trainable]
        kp_grads = []
        for start in range(0, keypoints.shape[1], DEFAULT_CHUNK):
            kp = keypoints[:, start:start + DEFAULT_CHUNK].detach().to(torch.float32)
            kp.requires_grad_(needs_kp)
            with torch.enable_grad():
                out = describe_torch(leaves[4:], kp, image_size, *leaves[:4],
                                     max_offset=max_offset, normalize=normalize)
            inputs = [kp, *trainable] if needs_kp else trainable
            chunk = torch.autograd.grad(out, inputs, grad_out[:, start:start + DEFAULT_CHUNK],
                                        allow_unused=True, materialize_grads=True)
            if needs_kp:
                kp_grads.append(chunk[0])
                chunk = chunk[1:]
            for total, g in zip(sums, chunk, strict=True):
                total += g
        found = iter(sums)
        grads = [next(found).to(t.dtype) if t is not None and need else None
                 for t, need in zip(originals, wanted, strict=True)]
        kp_grad = None
        if needs_kp:
            kp_grad = (torch.cat(kp_grads, dim=1) if kp_grads
                       else torch.zeros_like(keypoints, dtype=torch.float32))
            kp_grad = kp_grad.to(keypoints.dtype)
        return (None, None, None, None, None, kp_grad, *grads)


def describe_triton(
    features: Sequence[torch.Tensor],
    keypoints: torch.Tensor,
    image_size: tuple[int, int],
    predictor_weight: torch.Tensor,
    predictor_bias: torch.Tensor | None,
    aggregation_weight: torch.Tensor,
    aggregation_bias: torch.Tensor | None,
    *,
    max_offset: float = 128.0,
    normalize: bool = True,
    blocks: tuple[int, int, int] | None = None,
    precision: str = DEFAULT_PRECISION,
) -> torch.Tensor:
    """Descriptors (B, N, C_desc) fp32 from the fused kernels; same semantics as describe_torch.

    Differentiable with respect to the feature maps, keypoints and weights (backward through
    the chunked torch path). For tests: ``blocks`` = (BLOCK_K, BLOCK_M, BLOCK_C), clipped to
    the shapes as the autotuner's configurations are, replaces the autotuner (GPU) or the one
    interpreter configuration; ``precision`` is the fp32 ``tl.dot`` input precision.
    """
    return _DescribeTriton.apply(tuple(image_size), float(max_offset), bool(normalize),
                                 None if blocks is None else tuple(blocks), precision,
                                 keypoints, predictor_weight, predictor_bias,
                                 aggregation_weight, aggregation_bias, *features)
