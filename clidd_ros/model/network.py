"""The CLIDD network: backbone (1/2, 1/8, 1/32), detection head and CLIDD description head.

Module names follow the authors' state-dict layout (block1..3, conv1..3, score_head, dcn,
post_conv) so that an official release file loads with ``strict=True``.
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..kernels import HeadWeights, describe
from .config import CliddConfig, get_config


class BasicLayer(nn.Module):
    """conv (no bias) + BN + ReLU."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1, padding: int = 1):
        super().__init__()
        self.layer = nn.Sequential(
            nn.Conv2d(c_in, c_out, kernel, stride, padding, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer(x)


class ResNetBlock(nn.Module):
    """conv3x3-BN-ReLU-conv3x3-BN plus the skip (1x1 conv with bias when widths differ), ReLU."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.layer = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, 1, 1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False),
            nn.BatchNorm2d(c_out),
        )
        if c_in != c_out:
            self.skip = nn.Conv2d(c_in, c_out, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = self.skip(x) if hasattr(self, "skip") else x
        return F.relu(self.layer(x) + identity)


def _stage(c_in: int, c_out: int, blocks: int) -> list[nn.Module]:
    return [ResNetBlock(c_in if i == 0 else c_out, c_out) for i in range(blocks)]


class CLIDD(nn.Module):
    """Full network. ``forward`` returns (logit map (B, 1, H, W), [level1, level2, level3])."""

    def __init__(self, config: CliddConfig):
        super().__init__()
        self.config = config
        c1, c2, c3 = config.channels
        self.block1 = nn.Sequential(
            BasicLayer(3, c1, kernel=4, stride=2, padding=1),
            BasicLayer(c1, c1),
            ResNetBlock(c1, c1),
        )
        self.block2 = nn.Sequential(nn.AvgPool2d(4, 4), *_stage(c1, c2, config.r2))
        self.block3 = nn.Sequential(nn.AvgPool2d(4, 4), *_stage(c2, c3, config.r3))
        self.conv1 = nn.Conv2d(c1, config.c_det, 1)
        self.conv2 = nn.Conv2d(c2, config.c_det, 1)
        self.conv3 = nn.Conv2d(c3, config.c_det, 1)
        self.score_head = nn.Sequential(
            nn.Conv2d(config.c_det, config.c_det, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(config.c_det, 4, 3, 1, 1),
            nn.PixelShuffle(2),
        )
        offsets_out = config.offset_sets * config.m * 2
        self.dcn = nn.Conv2d(config.predictor_in, offsets_out, 1, bias=True)
        self.post_conv = nn.Conv2d(config.c_sum, config.c_desc, (1, config.m), bias=True)
        # Start with small offsets so initial samples stay near the keypoint.
        nn.init.normal_(self.dcn.weight, std=1e-3)
        nn.init.zeros_(self.dcn.bias)

    def backbone(self, image: torch.Tensor) -> list[torch.Tensor]:
        x1 = self.block1(image)
        x2 = self.block2(x1)
        x3 = self.block3(x2)
        return [x1, x2, x3]

    def detect(self, levels: list[torch.Tensor]) -> torch.Tensor:
        x1, x2, x3 = levels
        up = lambda t: F.interpolate(t, scale_factor=4, mode="bilinear", align_corners=False)  # noqa: E731
        fused = self.conv2(x2) + up(self.conv3(x3))
        fused = self.conv1(x1) + up(fused)
        return self.score_head(fused)

    def head_weights(self) -> HeadWeights:
        """The description head's parameters in the kernels' layout (views, no copies)."""
        cfg = self.config
        return HeadWeights(self.dcn.weight.flatten(1), self.dcn.bias,
                           self.post_conv.weight.flatten(1, 2).view(cfg.c_desc, cfg.c_sum, cfg.m),
                           self.post_conv.bias)

    def describe(self, levels: list[torch.Tensor], keypoints: torch.Tensor,
                 image_size: tuple[int, int], backend: str = "auto",
                 normalize: bool = True) -> torch.Tensor:
        """Descriptors (B, N, C_desc) at (B, N, 2) keypoints in network-input pixels."""
        return describe(levels, keypoints, image_size, self.head_weights(),
                        max_offset=self.config.max_offset, normalize=normalize, backend=backend)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        levels = self.backbone(image)
        return self.detect(levels), levels


def build_model(variant: str | CliddConfig = "A48", **overrides) -> CLIDD:
    """Bare network in training form (BatchNorm present, official state-dict layout)."""
    return CLIDD(get_config(variant, **overrides))


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                      conv.padding, conv.dilation, conv.groups, bias=True)
    with torch.no_grad():
        fused.weight.copy_(conv.weight * scale[:, None, None, None])
        bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
        fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
    return fused.to(conv.weight.device)


def fuse_bn(model: CLIDD) -> CLIDD:
    """Deployment form: every BatchNorm folded into the convolution before it (eval semantics)."""
    fused = copy.deepcopy(model).eval()
    for module in fused.modules():
        if not isinstance(module, nn.Sequential):
            continue
        children = list(module.children())
        for i in range(len(children) - 1):
            if isinstance(children[i], nn.Conv2d) and isinstance(children[i + 1], nn.BatchNorm2d):
                module[i] = _fold(children[i], children[i + 1])
                module[i + 1] = nn.Identity()
    return fused


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Parameters per part: backbone, detect, desc and total."""
    parts = {
        "backbone": ("block1", "block2", "block3"),
        "detect": ("conv1", "conv2", "conv3", "score_head"),
        "desc": ("dcn", "post_conv"),
    }
    counts = {
        part: sum(p.numel() for name in names for p in getattr(model, name).parameters())
        for part, names in parts.items()
    }
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts
