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
memory. Before the launches the wrapper copies the three feature maps to NHWC (skipped for
maps already channels-last; U128 at 480x640 in fp32: 3,148,800 values = 12.6 MB, freed when
the call returns). The weights are re-laid out once per parameter version and kept (a few
entries, :func:`_relaid`): the predictor weight transposed (C_in, P) and the aggregation
weight as (M, C_sum, D) (U128: 0.3 MB and 6.8 MB, 3.4 MB in fp16). Feature maps are fp32
or fp16; samples and accumulation are fp32, fp32 products use 3xTF32 (about fp32 accuracy),
fp16 maps use fp16 products with fp32 accumulation; the output is fp32. Semantics are those of
:mod:`.torch_ops`, including the ablations (single-level predictor, shared sampler).
Backward recomputes the chunked torch path chunk by chunk (:class:`_DescribeTriton`), so
training memory stays bounded too.

On a GPU the block sizes, warps and pipeline stages come from the autotuner: the
configurations in ``OFFSETS_CONFIGS`` / ``DESCRIPTOR_CONFIGS``, clipped to the shapes and
pruned to those whose shared memory (estimated by :func:`shared_memory_estimate`) fits the
device. The key holds the shapes, dtypes and compile-time switches, not N: a process tunes
once per variant (at warm-up, for its keypoint budget) and never again in live use.
:mod:`.triton_aot` compiles every configuration ahead of time for sm_90 and sm_87 on a CPU
and checks registers, spills and shared memory.

Under ``TRITON_INTERPRET=1`` (read when this module is imported) the kernels run on CPU
tensors with one block configuration unless ``blocks`` is given; that is how CI proves
equality with the torch path, the GPU's block configurations included.
"""
from __future__ import annotations

import contextlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
import triton
import triton.language as tl
from torch.autograd.function import once_differentiable

from ..backends import interpreter_mode
from .torch_ops import DEFAULT_CHUNK, HeadWeights, describe_torch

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
                   w_ptr, chan_start, p_count, outs,
                   C: tl.constexpr, BLOCK_K: tl.constexpr, BLOCK_C: tl.constexpr,
                   PRECISION: tl.constexpr):
    """acc (BLOCK_K, BLOCK_P) += point samples of one level @ its predictor weight slice
    (the output columns ``outs``)."""
    p00, p01, p10, p11, w00, w01, w10, w11 = _corners(
        kx[:, None], ky[:, None], scale_x, scale_y, batch, height, width, C)
    for c0 in range(0, C, BLOCK_C):
        chans = c0 + tl.arange(0, BLOCK_C)
        tile = _bilinear_tile(feat, chans, C, p00, p01, p10, p11, w00, w01, w10, w11)
        w_mask = (chans < C)[:, None] & (outs < p_count)[None, :]
        w = tl.load(w_ptr + (chan_start + chans)[:, None] * p_count + outs[None, :],
                    mask=w_mask, other=0.0)
        acc += tl.dot(tl.reshape(tile, (BLOCK_K, BLOCK_C)), w, input_precision=PRECISION)
    return acc


# Integer arguments are never specialised (value 1, multiples of 16): a new keypoint count or
# map size must not compile a new kernel in live use, and the ahead-of-time check compiles
# exactly what runs.
OFFSETS_INTS = ("h1", "w1", "h2", "w2", "h3", "w3", "n", "p_count")
DESCRIPTOR_INTS = (*OFFSETS_INTS, "c_sum", "d_count")


@triton.jit(do_not_specialize=list(OFFSETS_INTS))
def _offsets_kernel(f1, f2, f3, h1, w1, h2, w2, h3, w3, kp_ptr, w_ptr, b_ptr, out_ptr,
                    n, p_count, scale_x, scale_y, max_offset,
                    C1: tl.constexpr, C2: tl.constexpr, C3: tl.constexpr,
                    PRED_LEVELS: tl.constexpr, HAS_BIAS: tl.constexpr,
                    PRECISION: tl.constexpr, BLOCK_K: tl.constexpr, BLOCK_C: tl.constexpr,
                    BLOCK_P: tl.constexpr):
    """Clamped offsets (B, N, P) for a block of keypoints and a block of BLOCK_P outputs
    (grid axis 2: U128's 192 outputs in one tile spill registers); w_ptr: the (C_in, P)
    transposed predictor weight."""
    pid = tl.program_id(0)
    batch = tl.program_id(1)
    outs = tl.program_id(2) * BLOCK_P + tl.arange(0, BLOCK_P)
    ks = pid * BLOCK_K + tl.arange(0, BLOCK_K)
    row_mask = ks < n
    rows = (batch * n + ks).to(tl.int64)
    kx = tl.load(kp_ptr + rows * 2, mask=row_mask, other=0.0)
    ky = tl.load(kp_ptr + rows * 2 + 1, mask=row_mask, other=0.0)
    acc = tl.zeros((BLOCK_K, BLOCK_P), dtype=tl.float32)
    acc = _predict_level(acc, f1, batch, h1, w1, kx, ky, scale_x, scale_y,
                         w_ptr, 0, p_count, outs, C1, BLOCK_K, BLOCK_C, PRECISION)
    if PRED_LEVELS >= 2:
        acc = _predict_level(acc, f2, batch, h2, w2, kx, ky, scale_x, scale_y,
                             w_ptr, C1, p_count, outs, C2, BLOCK_K, BLOCK_C, PRECISION)
    if PRED_LEVELS >= 3:
        acc = _predict_level(acc, f3, batch, h3, w3, kx, ky, scale_x, scale_y,
                             w_ptr, C1 + C2, p_count, outs, C3, BLOCK_K, BLOCK_C, PRECISION)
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


@triton.jit(do_not_specialize=list(DESCRIPTOR_INTS))
def _descriptor_kernel(f1, f2, f3, h1, w1, h2, w2, h3, w3, kp_ptr, off_ptr, w_ptr, b_ptr,
                       out_ptr, n, p_count, c_sum, d_count, scale_x, scale_y,
                       C1: tl.constexpr, C2: tl.constexpr, C3: tl.constexpr, M: tl.constexpr,
                       SHARED: tl.constexpr, HAS_BIAS: tl.constexpr, NORMALIZE: tl.constexpr,
                       D_PAD: tl.constexpr, PRECISION: tl.constexpr, BLOCK_K: tl.constexpr,
                       BLOCK_M: tl.constexpr, BLOCK_C1: tl.constexpr, BLOCK_C2: tl.constexpr,
                       BLOCK_C3: tl.constexpr):
    """Descriptors (B, N, D) fp32 for a block of keypoints, from the offsets of kernel 1;
    w_ptr: the (M, C_sum, D) aggregation weight (fp16 for fp16 maps)."""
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
        norm = tl.sqrt_rn(tl.sum(acc * acc, axis=1))  # correctly rounded, as torch
        acc = acc / tl.maximum(norm, 1e-12)[:, None]
    tl.store(out_ptr + rows[:, None] * d_count + outs[None, :], acc,
             mask=row_mask[:, None] & out_mask[None, :])


class Blocks(NamedTuple):
    """One launch configuration of both kernels: block sizes (clipped to the shapes as the
    autotuner's are; the offsets kernel uses block_k and block_c), warps and pipeline stages."""

    block_k: int
    block_m: int
    block_c: int
    num_warps: int = 4
    num_stages: int = 1


# What the autotuner may try. One or two pipeline stages only: with three, the gathered
# corner tiles and the weight tile of the wide variants need 262-590 KB of shared memory,
# over any GPU's per-block limit. BLOCK_M = 1 keeps a wide level's tile at BLOCK_C channels;
# BLOCK_M = 4 fills the 16-wide products of the narrow variants (4-8 channels a level; the
# clipping lowers it for wider ones). Few configurations: each costs a compilation at
# warm-up and in the ahead-of-time check (`clidd-bench kernel --aot`), which compiles every
# one for sm_90 and sm_87 and checks that those kept fit in shared memory and spill nothing.
DESCRIPTOR_CONFIGS = (Blocks(32, 1, 32, 4), Blocks(32, 4, 16, 4), Blocks(64, 1, 32, 8),
                      Blocks(64, 1, 32, 8, 2))
OFFSETS_CONFIGS = (Blocks(32, 1, 32, 4), Blocks(64, 1, 32, 8))
OFFSETS_BLOCK_P = 64  # predictor outputs a program computes (U128 has 192)
# Tile elements per thread beyond which the descriptor kernel spills on sm_90 (U128: a
# 32 x 64 tile with 4 warps spills 428 bytes, a 32 x 32 one uses 207 registers), and the
# widest tile of samples x channels that BLOCK_M > 1 may make (U128 with 4 samples of 8
# channels spills 140 bytes on sm_90, 2 of 16 do not).
TILE_PER_THREAD = 8
SAMPLE_TILE = 64


def _offsets_blocks(channels: Sequence[int], p_count: int, block_k: int,
                    block_c: int) -> dict[str, int]:
    """Predictor block sizes: channel chunks no wider than the widest level (>= 16 for dot),
    at most OFFSETS_BLOCK_P outputs a program."""
    return {"BLOCK_K": block_k, "BLOCK_C": min(block_c, _pad(max(channels))),
            "BLOCK_P": min(OFFSETS_BLOCK_P, _pad(p_count))}


def _descriptor_blocks(channels: Sequence[int], m: int, block_k: int, block_m: int,
                       block_c: int, num_warps: int | None = None) -> dict[str, int]:
    """Descriptor block sizes: per-level channel chunks clipped to the level's width (and,
    given the warps, to TILE_PER_THREAD elements a thread and BLOCK_M to SAMPLE_TILE wide
    tiles), with BLOCK_M * BLOCK_C >= 16 (the smallest tl.dot reduction)."""
    block_m = min(block_m, triton.next_power_of_2(m))
    if num_warps is not None:
        block_m = min(block_m, max(1, SAMPLE_TILE // _pad(max(channels))))
        block_c = min(block_c, max(1, TILE_PER_THREAD * 32 * num_warps // (block_k * block_m)))
    blocks = {"BLOCK_K": block_k, "BLOCK_M": block_m}
    for level, width in enumerate(channels, 1):
        chunk = min(block_c, triton.next_power_of_2(width))
        blocks[f"BLOCK_C{level}"] = max(chunk, 16 // block_m)
    return blocks


def shared_memory_estimate(kernel: str, blocks: dict[str, int], num_stages: int,
                           element_bytes: int, d_pad: int = 0) -> int:
    """Bytes of shared memory a configuration needs, an upper bound of what triton 3.9
    allocates for sm_90 and sm_87 (the AOT check compares it with every configuration's):
    the weight tile, the fp32 accumulator's and the sampled tile's layout conversions, and
    per extra stage six more buffers of the sampled tile (the four gathered corners and the
    product's operands). ``d_pad``: the descriptor kernel's padded C_desc."""
    if kernel == "offsets":  # the predictor weight is fp32 whatever the maps
        width, outputs, weight_bytes = blocks["BLOCK_C"], blocks["BLOCK_P"], 4
    else:
        width = blocks["BLOCK_M"] * max(blocks[f"BLOCK_C{level}"] for level in (1, 2, 3))
        outputs, weight_bytes = d_pad, element_bytes
    weight = width * outputs * weight_bytes
    accumulator = blocks["BLOCK_K"] * outputs * 4
    tile = blocks["BLOCK_K"] * width * element_bytes
    return weight + accumulator + tile + (num_stages - 1) * 6 * tile


_MAX_SHARED: dict[int, int] = {}


def device_shared_memory(device: torch.device) -> int | None:
    """Shared memory per block of a CUDA device (bytes); None elsewhere (the interpreter)."""
    if device.type != "cuda" or INTERPRETED:
        return None
    index = device.index if device.index is not None else torch.cuda.current_device()
    if index not in _MAX_SHARED:
        properties = triton.runtime.driver.active.utils.get_device_properties(index)
        _MAX_SHARED[index] = properties["max_shared_mem"]
    return _MAX_SHARED[index]


def clip_configs(configs, blocks: Callable[[triton.Config], dict[str, int]], kernel: str,
                 element_bytes: int, d_pad: int, max_shared: int | None):
    """Every config clipped to the shapes, duplicates dropped (block sizes, warps and stages
    all count), and those whose estimated shared memory exceeds ``max_shared`` pruned; the
    smallest stays when none fits, so the autotuner always has one."""
    clipped = {}
    for cfg in configs:
        kwargs = blocks(cfg)
        clipped.setdefault((tuple(sorted(kwargs.items())), cfg.num_warps, cfg.num_stages),
                           triton.Config(kwargs, num_warps=cfg.num_warps,
                                         num_stages=cfg.num_stages))
    kept = list(clipped.values())
    if max_shared is None:
        return kept

    def need(cfg):
        return shared_memory_estimate(kernel, cfg.kwargs, cfg.num_stages, element_bytes,
                                      d_pad)
    fitting = [cfg for cfg in kept if need(cfg) <= max_shared]
    return fitting or [min(kept, key=need)]


def _offsets_config_blocks(channels, p_count):
    return lambda cfg: _offsets_blocks(channels, p_count, cfg.kwargs["BLOCK_K"],
                                       cfg.kwargs["BLOCK_C"])


def _descriptor_config_blocks(channels, m):
    return lambda cfg: _descriptor_blocks(channels, m, cfg.kwargs["BLOCK_K"],
                                          cfg.kwargs["BLOCK_M"], cfg.kwargs["BLOCK_C"],
                                          cfg.num_warps)


def _prune_offsets(configs, named_args, **kwargs):
    maps = named_args["f1"]
    channels = (kwargs["C1"], kwargs["C2"], kwargs["C3"])
    return clip_configs(configs, _offsets_config_blocks(channels, named_args["p_count"]),
                        "offsets", maps.element_size(), 0, device_shared_memory(maps.device))


def _prune_descriptors(configs, named_args, **kwargs):
    maps = named_args["f1"]
    return clip_configs(configs, _descriptor_config_blocks((kwargs["C1"], kwargs["C2"],
                                                            kwargs["C3"]), kwargs["M"]),
                        "descriptor", maps.element_size(), kwargs["D_PAD"],
                        device_shared_memory(maps.device))


def _autotune_configs(blocks: Sequence[Blocks], offsets: bool) -> list[triton.Config]:
    return [triton.Config({"BLOCK_K": b.block_k, "BLOCK_C": b.block_c} if offsets else
                          {"BLOCK_K": b.block_k, "BLOCK_M": b.block_m, "BLOCK_C": b.block_c},
                          num_warps=b.num_warps, num_stages=b.num_stages) for b in blocks]


# Keyed on every compile-time switch (the autotuner adds the tensors' dtypes), never on N:
# cache_results keeps the choice on disk (triton's cache), so a restart does not re-time.
_offsets_tuned = triton.autotune(
    configs=_autotune_configs(OFFSETS_CONFIGS, offsets=True),
    key=["C1", "C2", "C3", "PRED_LEVELS", "HAS_BIAS", "p_count", "PRECISION"],
    prune_configs_by={"early_config_prune": _prune_offsets}, cache_results=True,
)(_offsets_kernel)

_descriptor_tuned = triton.autotune(
    configs=_autotune_configs(DESCRIPTOR_CONFIGS, offsets=False),
    key=["C1", "C2", "C3", "M", "SHARED", "HAS_BIAS", "NORMALIZE", "D_PAD", "PRECISION"],
    prune_configs_by={"early_config_prune": _prune_descriptors}, cache_results=True,
)(_descriptor_kernel)

# Under the interpreter the cost is per operation, not per element: one fixed configuration
# with every sample and every channel of a level in one tile keeps CI runs short.
_INTERPRET_BLOCK_K = 32
WHOLE_LEVEL = 1 << 30  # a block_c that the clipping turns into the level's width


def _pad(value: int) -> int:
    """Power-of-two block dimension, at least 16 (the smallest tl.dot operand)."""
    return max(16, triton.next_power_of_2(value))


def _check(features, keypoints, image_size, weights: HeadWeights) -> tuple[int, int]:
    """Validate shapes, dtypes and devices; returns (offset sets, predictor levels)."""
    predictor_weight, predictor_bias, aggregation_weight, aggregation_bias = weights
    if len(features) != LEVELS:
        raise ValueError(f"the Triton kernel takes {LEVELS} feature levels, got {len(features)}")
    if keypoints.ndim != 3 or keypoints.shape[-1] != 2:
        raise ValueError(f"keypoints must be (B, N, 2), got {tuple(keypoints.shape)}")
    if len(image_size) != 2 or min(image_size) <= 0:
        raise ValueError(f"image_size must be (H, W) with H, W > 0, got {tuple(image_size)}")
    batch, device = keypoints.shape[0], keypoints.device
    for level, feature in enumerate(features, 1):
        if feature.ndim != 4 or feature.shape[0] != batch:
            raise ValueError(f"level {level} must be (B={batch}, C, H, W), "
                             f"got {tuple(feature.shape)}")
        if min(feature.shape[1:]) == 0:
            raise ValueError(f"level {level} is empty: (B, C, H, W) = {tuple(feature.shape)}")
        if feature.dtype not in (torch.float32, torch.float16):
            raise TypeError(f"feature maps must be float32 or float16, got {feature.dtype}")
        if feature.device != device:
            raise ValueError(f"level {level} is on {feature.device}, the keypoints on {device}")
    if len({feature.dtype for feature in features}) != 1:
        raise TypeError("all feature levels must share one dtype")
    for name, tensor in weights._asdict().items():
        if tensor is not None and tensor.device != device:
            raise ValueError(f"{name} is on {tensor.device}, the keypoints on {device}")
    channels = [feature.shape[1] for feature in features]
    if aggregation_weight.ndim != 3 or predictor_weight.ndim != 2:
        raise ValueError("aggregation_weight must be (C_desc, C_sum, M) and predictor_weight "
                         f"(P, C_in), got {tuple(aggregation_weight.shape)} and "
                         f"{tuple(predictor_weight.shape)}")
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
    for name, bias, count in (("predictor_bias", predictor_bias, rows),
                              ("aggregation_bias", aggregation_bias, c_desc)):
        if bias is not None and tuple(bias.shape) != (count,):
            raise ValueError(f"{name} must have shape ({count},), got {tuple(bias.shape)}")
    return sets, prefix.index(c_in) + 1


# Re-laid-out weights by source tensor: (address, shape, strides, dtype, device, version).
# Each entry holds its source, so the address cannot be reused while the entry lives; a
# weight changed in place has a new version (training: one re-layout per optimiser step).
_LAYOUTS: OrderedDict[tuple, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
_LAYOUT_ENTRIES = 8


def _relaid(tensor: torch.Tensor, layout: str,
            make: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``make(tensor)``, computed once per version of ``tensor`` (a small LRU cache)."""
    source = tensor.detach()
    try:
        version = source._version
    except RuntimeError:  # an inference-mode tensor has no version counter: no caching
        return make(source)
    key = (layout, source.data_ptr(), tuple(source.shape), source.stride(), source.dtype,
           source.device, version)
    entry = _LAYOUTS.get(key)
    if entry is None:
        entry = _LAYOUTS[key] = (source, make(source))
        while len(_LAYOUTS) > _LAYOUT_ENTRIES:
            _LAYOUTS.popitem(last=False)
    else:
        _LAYOUTS.move_to_end(key)
    return entry[1]


class LaunchPlan(NamedTuple):
    """The compile-time switches of both kernels for one set of shapes (what the autotuner
    keys on, besides the dtypes), shared by the launches and the ahead-of-time check."""

    offsets: dict
    descriptor: dict


def launch_plan(channels: Sequence[int], m: int, c_desc: int, sets: int, pred_levels: int,
                has_predictor_bias: bool, has_aggregation_bias: bool, normalize: bool,
                precision: str) -> LaunchPlan:
    shape = dict(C1=channels[0], C2=channels[1], C3=channels[2])
    return LaunchPlan(
        offsets=dict(PRED_LEVELS=pred_levels, HAS_BIAS=has_predictor_bias,
                     PRECISION=precision, **shape),
        descriptor=dict(M=m, SHARED=sets == 1, HAS_BIAS=has_aggregation_bias,
                        NORMALIZE=normalize, D_PAD=_pad(c_desc), PRECISION=precision,
                        **shape))


def _forward(features, keypoints, image_size, weights: HeadWeights, max_offset, normalize,
             blocks, precision) -> torch.Tensor:
    sets, pred_levels = _check(features, keypoints, image_size, weights)
    predictor_weight, predictor_bias, aggregation_weight, aggregation_bias = weights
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
    pred_w = _relaid(predictor_weight, "predictor (C_in, P) fp32",
                     lambda w: w.to(torch.float32).t().contiguous())
    agg_dtype = torch.float16 if half else torch.float32
    agg_w = _relaid(aggregation_weight, f"aggregation (M, C_sum, D) {agg_dtype}",
                    lambda w: w.permute(2, 1, 0).to(agg_dtype).contiguous())
    pred_b = (_relaid(predictor_bias, "bias fp32", lambda b: b.to(torch.float32).contiguous())
              if predictor_bias is not None else pred_w)
    agg_b = (_relaid(aggregation_bias, "bias fp32", lambda b: b.to(torch.float32).contiguous())
             if aggregation_bias is not None else out)
    offsets = torch.empty(batch, count, p_count, device=device, dtype=torch.float32)
    height, width = image_size
    sizes = [dim for f in features for dim in f.shape[2:]]
    channels = [f.shape[1] for f in features]
    plan = launch_plan(channels, m, c_desc, sets, pred_levels, predictor_bias is not None,
                       aggregation_bias is not None, normalize, precision)
    offsets_args = (*maps, *sizes, kp, pred_w, pred_b, offsets, count, p_count,
                    2.0 / width, 2.0 / height, float(max_offset))
    descriptor_args = (*maps, *sizes, kp, offsets, agg_w, agg_b, out, count, p_count,
                       c_sum, c_desc, 2.0 / width, 2.0 / height)
    # Launch on the tensors' GPU, not the current one (several GPUs in one process).
    with torch.cuda.device(device) if device.type == "cuda" else contextlib.nullcontext():
        if blocks is not None or INTERPRETED:
            chosen = blocks or Blocks(_INTERPRET_BLOCK_K, m, WHOLE_LEVEL)
            grid = (triton.cdiv(count, chosen.block_k), batch)
            launch = dict(num_warps=chosen.num_warps, num_stages=chosen.num_stages)
            predictor_blocks = _offsets_blocks(channels, p_count, chosen.block_k,
                                               chosen.block_c)
            _offsets_kernel[(*grid, triton.cdiv(p_count, predictor_blocks["BLOCK_P"]))](
                *offsets_args, **plan.offsets, **launch, **predictor_blocks)
            _descriptor_kernel[grid](*descriptor_args, **plan.descriptor, **launch,
                                     **_descriptor_blocks(
                                         channels, m, chosen.block_k, chosen.block_m,
                                         chosen.block_c, None if blocks is None else
                                         chosen.num_warps))
        else:
            _offsets_tuned[lambda meta: (triton.cdiv(count, meta["BLOCK_K"]), batch,
                                         triton.cdiv(p_count, meta["BLOCK_P"]))](
                *offsets_args, **plan.offsets)
            _descriptor_tuned[lambda meta: (triton.cdiv(count, meta["BLOCK_K"]), batch)](
                *descriptor_args, **plan.descriptor)
    return out


class _DescribeTriton(torch.autograd.Function):
    """Triton forward; backward recomputes the torch path chunk by chunk (bounded memory).
    The backward is not itself differentiable (once_differentiable)."""

    @staticmethod
    def forward(ctx, image_size, max_offset, normalize, blocks, precision, keypoints,
                predictor_weight, predictor_bias, aggregation_weight, aggregation_bias,
                *features):
        ctx.settings = (image_size, max_offset, normalize)
        ctx.save_for_backward(keypoints, predictor_weight, predictor_bias, aggregation_weight,
                              aggregation_bias, *features)
        weights = HeadWeights(predictor_weight, predictor_bias, aggregation_weight,
                              aggregation_bias)
        return _forward(features, keypoints, image_size, weights, max_offset, normalize, blocks,
                        precision)

    @staticmethod
    @once_differentiable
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
                out = describe_torch(leaves[4:], kp, image_size, HeadWeights(*leaves[:4]),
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


def describe_triton(features: Sequence[torch.Tensor], keypoints: torch.Tensor,
                    image_size: tuple[int, int], weights: HeadWeights, *,
                    max_offset: float = 128.0, normalize: bool = True,
                    blocks: Sequence[int] | None = None,
                    precision: str = DEFAULT_PRECISION) -> torch.Tensor:
    """Descriptors (B, N, C_desc) fp32 from the fused kernels; same semantics as describe_torch.

    Differentiable with respect to the feature maps, keypoints and weights (backward through
    the chunked torch path). For tests: ``blocks`` = (BLOCK_K, BLOCK_M, BLOCK_C[, num_warps,
    num_stages]) (:class:`Blocks`; 4 warps and 1 stage when left out), clipped to the shapes
    as the autotuner's configurations are, replaces the autotuner (GPU) or the one interpreter
    configuration; ``precision`` is the fp32 ``tl.dot`` input precision.
    """
    return _DescribeTriton.apply(tuple(image_size), float(max_offset), bool(normalize),
                                 None if blocks is None else Blocks(*blocks), precision,
                                 keypoints, *weights, *features)


# Max abs difference of unit descriptors; the tests hold sound kernels to 1e-4, so only a
# real fault (a wrong layout, a miscompiled tile) trips it.
SELF_TEST_TOLERANCE = 1e-3
SELF_TEST_IMAGE = (64, 64)
WARM_UP_IMAGE = (480, 640)


def self_test(describe: Callable[[str, list[torch.Tensor], torch.Tensor, tuple[int, int]],
                                 torch.Tensor],
              channels: Sequence[int], device: torch.device,
              keypoint_budget: int) -> str | None:
    """Warm up and check the fused kernels before they serve: None when they agree with torch,
    else the reason (the mismatch, or the error a launch raised), for a fallback to torch.

    ``describe(backend, levels, keypoints, image_size)`` is the caller's description head
    (its real weights). On a GPU it first runs once with ``keypoint_budget`` keypoints on
    maps of a 480x640 image, so the autotuner picks its configurations for the budget there
    and never in live use; then both backends describe 40 keypoints (image borders included)
    on small random maps, and the largest difference must stay within SELF_TEST_TOLERANCE.
    """
    gen = torch.Generator().manual_seed(0)

    def inputs(image, count):
        height, width = image
        levels = [torch.randn(1, c, height // s, width // s, generator=gen).to(device)
                  for c, s in zip(channels, (2, 8, 32), strict=True)]
        keypoints = torch.rand(1, count, 2, generator=gen) * torch.tensor(
            [width - 1.0, height - 1.0])
        keypoints[0, :4] = torch.tensor([[0.0, 0.0], [width - 1.0, height - 1.0],
                                         [-0.5, height / 2], [width + 2.0, 3.25]])
        return levels, keypoints.to(device)

    try:
        if not INTERPRETED:
            levels, keypoints = inputs(WARM_UP_IMAGE, max(keypoint_budget, 4))
            describe("triton", levels, keypoints, WARM_UP_IMAGE)
        levels, keypoints = inputs(SELF_TEST_IMAGE, 40)
        fused = describe("triton", levels, keypoints, SELF_TEST_IMAGE)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    except Exception as exc:  # a compile error, OutOfResources, an illegal address ...
        return f"the fused kernels failed to run: {type(exc).__name__}: {exc}"
    reference = describe("torch", levels, keypoints, SELF_TEST_IMAGE)
    worst = (fused - reference).abs().max().item()
    if not worst <= SELF_TEST_TOLERANCE:  # NaN included
        return (f"the fused kernels disagree with torch: max |difference| {worst:.3g} > "
                f"{SELF_TEST_TOLERANCE:g} on a 40-keypoint self-test")
    return None
