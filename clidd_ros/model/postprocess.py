"""Dense logit map -> sparse keypoints: NMS, border, threshold, top-k, optional sub-pixel."""
from __future__ import annotations

import torch
import torch.nn.functional as F

BORDER = 4


def window_max(logits: torch.Tensor, radius: int) -> torch.Tensor:
    """Max over each (2r+1)^2 window (-inf outside), as separable running maxima of shifted
    views: equal to max_pool2d(k=2r+1, stride=1, padding=r) and ~3x faster on CPU."""
    height, width = logits.shape[-2:]
    padded = F.pad(logits, (radius, radius, radius, radius), value=float("-inf"))
    rows = padded[..., :, :width]
    for shift in range(1, 2 * radius + 1):
        rows = torch.maximum(rows, padded[..., :, shift:shift + width])
    result = rows[..., :height, :]
    for shift in range(1, 2 * radius + 1):
        result = torch.maximum(result, rows[..., shift:shift + height, :])
    return result


def nms_mask(logits: torch.Tensor, radius: int) -> torch.Tensor:
    """True where a pixel equals the max of its (2r+1)^2 window (radius 0: every pixel)."""
    if radius <= 0:
        return torch.ones_like(logits, dtype=torch.bool)
    return logits == window_max(logits, radius)


def soft_argmax_refine(logits: torch.Tensor, keypoints: torch.Tensor, radius: int) -> torch.Tensor:
    """Shift integer keypoints (N, 2) by the softmax-weighted mean offset in their window."""
    r = max(radius, 1)
    height, width = logits.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(-r, r + 1), torch.arange(-r, r + 1), indexing="ij")
    dx = xs.flatten().to(logits)
    dy = ys.flatten().to(logits)
    px = (keypoints[:, None, 0].long() + dx.long()).clamp(0, width - 1)
    py = (keypoints[:, None, 1].long() + dy.long()).clamp(0, height - 1)
    window = logits[py, px]
    weights = torch.softmax(window - window.max(dim=1, keepdim=True).values, dim=1)
    return keypoints + torch.stack([(weights * dx).sum(1), (weights * dy).sum(1)], dim=1)


def select_keypoints(
    logits: torch.Tensor,
    max_keypoints: int,
    nms_radius: int = 2,
    score_threshold: float | None = None,
    border: int = BORDER,
    subpixel: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per image of a (B, 1, H, W) logit map: (keypoints (N, 2) x,y float, scores (N,)).

    Keypoints are network-input pixel coordinates of pixel centres (integer unless subpixel).
    """
    batch, _, height, width = logits.shape
    keep = nms_mask(logits, nms_radius)
    if border > 0:
        keep[..., :border, :] = False
        keep[..., height - border:, :] = False
        keep[..., :, :border] = False
        keep[..., :, width - border:] = False
    if score_threshold is not None:
        keep &= logits > score_threshold
    results = []
    for b in range(batch):
        # Top-k among the NMS survivors only (a few % of the pixels): ~3x cheaper on CPU
        # than top-k over the whole map with the others set to -inf.
        candidates = keep[b].flatten().nonzero().squeeze(1)
        candidate_scores = logits[b].flatten()[candidates]
        scores, order = candidate_scores.topk(min(max_keypoints, len(candidates)))
        index = candidates[order]
        keypoints = torch.stack([index % width, index // width], dim=1).to(logits.dtype)
        if subpixel and len(keypoints):
            keypoints = soft_argmax_refine(logits[b, 0], keypoints, nms_radius)
        results.append((keypoints, scores))
    return results
