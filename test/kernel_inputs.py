"""Shared inputs for the kernel tests: small maps, border keypoints, offsets that leave the maps."""
from __future__ import annotations

import torch

from clidd_ros.kernels import HeadWeights
from clidd_ros.model.config import CliddConfig

IMAGE = (64, 64)  # input pixels (H, W): levels 32x32, 8x8, 2x2
MAX_OFFSET = 24.0  # small enough that the clamp is exercised, large enough to leave the maps


def border_points(height: int, width: int) -> torch.Tensor:
    """Corners, edges and half-pixel positions just outside the image (all sampled)."""
    return torch.tensor([
        [0.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0], [width - 1.0, 0.0],
        [-0.5, 10.0], [width - 0.5, 3.25], [17.25, -0.5], [5.0, height - 0.5],
        [-3.0, -3.0], [width + 2.0, height / 2],
    ])


def make_inputs(cfg: CliddConfig, batch: int, count: int, *, seed: int = 0,
                image: tuple[int, int] = IMAGE, dtype: torch.dtype = torch.float32,
                device: str | torch.device = "cpu"):
    """(features, keypoints, image_size, HeadWeights) for ``describe_*``; the first keypoints
    of every image are on the border and the predictor bias spreads offsets over about
    +-2 max_offset (so some are clamped and many samples fall outside the maps)."""
    gen = torch.Generator().manual_seed(seed)
    height, width = image
    features = [torch.randn(batch, c, height // s, width // s, generator=gen)
                for c, s in zip(cfg.channels, (2, 8, 32), strict=True)]
    keypoints = torch.rand(batch, count, 2, generator=gen) * torch.tensor([width - 1.0,
                                                                          height - 1.0])
    border = border_points(height, width)
    keypoints[:, :min(count, len(border))] = border[:count]
    rows = cfg.offset_sets * cfg.m * 2
    pred_w = torch.randn(rows, cfg.predictor_in, generator=gen) * 3.0 / cfg.predictor_in ** 0.5
    pred_b = torch.randn(rows, generator=gen) * MAX_OFFSET
    agg_w = torch.randn(cfg.c_desc, cfg.c_sum, cfg.m, generator=gen) / (cfg.c_sum * cfg.m) ** 0.5
    agg_b = torch.randn(cfg.c_desc, generator=gen) * 0.1
    tensors = [*features, keypoints, pred_w, pred_b, agg_w, agg_b]
    tensors = [t.to(device) for t in tensors]
    features = [f.to(dtype) for f in tensors[:3]]
    keypoints, *weights = tensors[3:]
    return features, keypoints, image, HeadWeights(*weights)
