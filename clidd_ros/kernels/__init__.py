"""Description-head kernels: a fused Triton kernel (GPU) and a chunked torch path (CPU).

``describe(backend=...)`` takes every name of :data:`clidd_ros.backends.BACKENDS`; the CPU
engines run the whole network, not only this head, so the Extractor routes them, and here
they compute the head as ``torch`` does.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

from ..backends import resolve_backend
from .torch_ops import HeadWeights, describe_torch, describe_unfused


def describe(features: Sequence[torch.Tensor], keypoints: torch.Tensor,
             image_size: tuple[int, int], weights: HeadWeights, *, max_offset: float = 128.0,
             normalize: bool = True, backend: str = "auto") -> torch.Tensor:
    """CLIDD descriptors (B, N, C_desc) for keypoints (B, N, 2) on three (B, C_l, H_l, W_l) levels.

    ``weights``: the head's tensors (:class:`HeadWeights`); see torch_ops for the exact
    semantics, which every backend reproduces.
    """
    chosen = resolve_backend(backend, keypoints.device)
    # An engine computes this head as describe_torch does (same graph, traced from it).
    if chosen == "triton":
        from .triton_ops import describe_triton
        return describe_triton(features, keypoints, image_size, weights, max_offset=max_offset,
                               normalize=normalize)
    return describe_torch(features, keypoints, image_size, weights, max_offset=max_offset,
                          normalize=normalize)


__all__ = ["HeadWeights", "describe", "describe_torch", "describe_unfused"]
