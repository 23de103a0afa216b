"""Description-head kernels: a fused Triton kernel (GPU) and a chunked torch path (CPU).

``resolve_backend`` also accepts the CPU engines (``onnxruntime``, ``openvino``,
:mod:`clidd_ros.engines`): they run the whole network, not only this head, so the Extractor
routes them; here they only need to be installed and on the CPU.
"""
from __future__ import annotations

import os
from collections.abc import Sequence

import torch

from ..engines import ENGINES, require_engine
from .torch_ops import describe_torch, describe_unfused

BACKENDS = ("auto", "torch", "triton", *ENGINES)


def triton_available() -> bool:
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return True


def interpreter_mode() -> bool:
    """True under TRITON_INTERPRET=1, where Triton kernels run on CPU tensors (tests only)."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def resolve_backend(backend: str, device: torch.device) -> str:
    """Pick the concrete backend for a device; a clear error when the request cannot be met."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return "torch"
    if backend in ENGINES:
        require_engine(backend, device.type)  # EngineUnavailable says how to install it
        return backend
    usable = triton_available() and (device.type == "cuda" or interpreter_mode())
    if backend == "triton" and not usable:
        reason = "triton is not installed" if not triton_available() else (
            f"the device is {device.type!r}; the Triton kernel needs CUDA "
            "(or TRITON_INTERPRET=1 for tests)")
        raise RuntimeError(f"backend='triton' is unavailable: {reason}")
    if backend == "auto":
        return "triton" if usable and device.type == "cuda" else "torch"
    return "triton"


def describe(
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
    backend: str = "auto",
) -> torch.Tensor:
    """CLIDD descriptors (B, N, C_desc) for keypoints (B, N, 2) on three (B, C_l, H_l, W_l) levels.

    predictor_weight: (S*M*2, C_in), aggregation_weight: (C_desc, C_sum, M); see torch_ops for
    the exact semantics, which every backend reproduces.
    """
    chosen = resolve_backend(backend, keypoints.device)
    args = (features, keypoints, image_size, predictor_weight, predictor_bias,
            aggregation_weight, aggregation_bias)
    # An engine computes this head as describe_torch does (same graph, traced from it).
    if chosen == "triton":
        from .triton_ops import describe_triton
        return describe_triton(*args, max_offset=max_offset, normalize=normalize)
    return describe_torch(*args, max_offset=max_offset, normalize=normalize)


__all__ = ["BACKENDS", "describe", "describe_torch", "describe_unfused", "resolve_backend",
           "triton_available", "interpreter_mode"]
