"""Reference (torch) implementation of the CLIDD description head.

Semantics shared by every backend:

* ``keypoints`` are (B, N, 2) pixel coordinates (x, y) of the network input; an integer
  coordinate is the centre of that pixel, so it is sampled at ``(x + 0.5, y + 0.5)``.
* Every level is sampled bilinearly with normalised coordinates, ``align_corners=False`` and
  zeros outside the map, so one normalised grid serves all three levels.
* Cross-layer predictor: one sample per level at the keypoint, concatenated, then a point-wise
  linear map to ``offset_sets * M * 2`` offsets in input pixels, clamped to +-max_offset.
* Layer-independent sampler: level ``l`` is sampled at ``keypoint + offsets[set(l)]`` and its
  M samples are projected by ``aggregation_weight[:, level channels, :]``; the partial
  descriptors are summed over levels (the paper's layer-wise decomposition), plus the bias.

The chunked path keeps peak memory at O(chunk * C_sum * M) whatever N; it is the CPU path and
the autograd path used for training.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F

DEFAULT_CHUNK = 2048


class HeadWeights(NamedTuple):
    """The description head's learned tensors, as every backend takes them.

    predictor_weight: (S*M*2, C_in), the cross-layer predictor; predictor_bias: (S*M*2,);
    aggregation_weight: (C_desc, C_sum, M), the layer-independent sampler's projection;
    aggregation_bias: (C_desc,). Either bias may be None. ``CLIDD.head_weights()`` builds it
    from a model's parameters (views, no copies).
    """

    predictor_weight: torch.Tensor
    predictor_bias: torch.Tensor | None
    aggregation_weight: torch.Tensor
    aggregation_bias: torch.Tensor | None


def to_grid(points: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Pixel coordinates (..., 2) -> normalised [-1, 1] grid coordinates (align_corners=False)."""
    height, width = image_size
    scale = points.new_tensor([2.0 / width, 2.0 / height])
    return (points + 0.5) * scale - 1.0


def sample_level(feature: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a (B, C, H, W) map at a (B, K, M, 2) grid -> (B, C, K, M)."""
    return F.grid_sample(feature, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def predict_offsets(
    features: Sequence[torch.Tensor],
    keypoints: torch.Tensor,
    image_size: tuple[int, int],
    predictor_weight: torch.Tensor,
    predictor_bias: torch.Tensor | None,
    max_offset: float,
) -> torch.Tensor:
    """Offsets (B, K, S, M, 2) in input pixels; S = rows of predictor_weight // (2 M) sets.

    The predictor reads the first ``predictor_weight.shape[1]`` channels of the concatenated
    levels: all of them (cross-layer) or level 1 only (single-level ablation).
    """
    grid = to_grid(keypoints, image_size)[:, :, None, :]
    needed = predictor_weight.shape[1]
    samples, have = [], 0
    for feature in features:
        if have >= needed:
            break
        samples.append(sample_level(feature, grid)[..., 0])
        have += feature.shape[1]
    point_features = torch.cat(samples, dim=1)  # (B, C, K)
    offsets = torch.einsum("bck,oc->bko", point_features, predictor_weight)
    if predictor_bias is not None:
        offsets = offsets + predictor_bias
    return offsets.clamp(-max_offset, max_offset)


def _describe_chunk(features, keypoints, image_size, weights: HeadWeights, m, max_offset):
    batch, count, _ = keypoints.shape
    offsets = predict_offsets(features, keypoints, image_size, weights.predictor_weight,
                              weights.predictor_bias, max_offset)
    offsets = offsets.view(batch, count, -1, m, 2)
    shared = offsets.shape[2] == 1
    aggregation_weight = weights.aggregation_weight
    c_desc = aggregation_weight.shape[0]
    descriptors = None
    start = 0
    for level, feature in enumerate(features):
        channels = feature.shape[1]
        # (B, M, K, 2) grid -> (B, C_l, M, K) samples: the (C_l * M, K) view meets the
        # (C_desc, C_l * M) weight slice in one matmul, without a copy of the samples.
        points = keypoints[:, None, :, :] + offsets[:, :, 0 if shared else level].transpose(1, 2)
        samples = sample_level(feature, to_grid(points, image_size))
        weight = aggregation_weight[:, start:start + channels, :].reshape(c_desc, channels * m)
        partial = weight @ samples.reshape(batch, channels * m, count)  # (B, C_desc, K)
        descriptors = partial if descriptors is None else descriptors + partial
        start += channels
    descriptors = descriptors.transpose(1, 2).contiguous()
    if weights.aggregation_bias is not None:
        descriptors = descriptors + weights.aggregation_bias
    return descriptors


def describe_torch(features: Sequence[torch.Tensor], keypoints: torch.Tensor,
                   image_size: tuple[int, int], weights: HeadWeights, *,
                   max_offset: float = 128.0, normalize: bool = True,
                   chunk_size: int = DEFAULT_CHUNK) -> torch.Tensor:
    """Descriptors (B, N, C_desc) for keypoints (B, N, 2) on three (B, C_l, H_l, W_l) levels,
    computed chunk by chunk of keypoints."""
    batch, count, _ = keypoints.shape
    c_desc, _, m = weights.aggregation_weight.shape
    if count == 0:
        return keypoints.new_zeros(batch, 0, c_desc)
    chunks = [
        _describe_chunk(features, keypoints[:, start:start + chunk_size], image_size, weights,
                        m, max_offset)
        for start in range(0, count, chunk_size)
    ]
    descriptors = torch.cat(chunks, dim=1) if len(chunks) > 1 else chunks[0]
    return F.normalize(descriptors, p=2, dim=-1) if normalize else descriptors


def describe_unfused(features: Sequence[torch.Tensor], keypoints: torch.Tensor,
                     image_size: tuple[int, int], weights: HeadWeights, *,
                     max_offset: float = 128.0, normalize: bool = True) -> torch.Tensor:
    """The ordinary implementation, kept as the benchmark baseline: every level's samples for
    all N keypoints go into one (B, C_sum, N, M) tensor, then one aggregation matmul."""
    batch, count, _ = keypoints.shape
    c_desc, c_sum, m = weights.aggregation_weight.shape
    if count == 0:
        return keypoints.new_zeros(batch, 0, c_desc)
    offsets = predict_offsets(features, keypoints, image_size, weights.predictor_weight,
                              weights.predictor_bias, max_offset).view(batch, count, -1, m, 2)
    shared = offsets.shape[2] == 1
    sampled = torch.cat([
        sample_level(feature, to_grid(keypoints[:, :, None, :]
                                      + offsets[:, :, 0 if shared else level], image_size))
        for level, feature in enumerate(features)
    ], dim=1)
    flat = sampled.permute(0, 2, 1, 3).reshape(batch, count, c_sum * m)
    descriptors = flat @ weights.aggregation_weight.reshape(c_desc, c_sum * m).t()
    if weights.aggregation_bias is not None:
        descriptors = descriptors + weights.aggregation_bias
    return F.normalize(descriptors, p=2, dim=-1) if normalize else descriptors
