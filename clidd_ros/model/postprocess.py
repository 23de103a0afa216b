"""Dense logit map -> sparse keypoints: NMS, border, threshold, top-k, optional sub-pixel.

An engine backend does NMS, border and top-k in its dense graph (clidd_ros.engines.export);
:func:`keypoints_from_top_k` finishes its result by the same rules."""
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
        results.append((_keypoints_at(candidates[order], logits[b, 0], nms_radius, subpixel),
                        scores))
    return results


def keypoints_from_top_k(
    logits: torch.Tensor,
    top_scores: torch.Tensor,
    top_indices: torch.Tensor,
    nms_radius: int = 2,
    score_threshold: float | None = None,
    subpixel: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """:func:`select_keypoints`'s result from a top-k done elsewhere by the same rules (NMS,
    border, the max_keypoints highest logits: an engine's dense graph): (B, K) scores, best
    first, -inf past the pixels that survived, and their flat indices y * W + x into the
    (B, 1, H, W) ``logits``; the threshold and the sub-pixel refinement are applied here."""
    if top_scores.shape != top_indices.shape or top_scores.shape[0] != logits.shape[0]:
        raise ValueError(f"top-k scores {tuple(top_scores.shape)} and indices "
                         f"{tuple(top_indices.shape)} do not fit logits {tuple(logits.shape)}")
    floor = float("-inf") if score_threshold is None else score_threshold
    results = []
    for b, (scores, indices) in enumerate(zip(top_scores, top_indices, strict=True)):
        kept = scores > floor
        results.append((_keypoints_at(indices[kept], logits[b, 0], nms_radius, subpixel),
                        scores[kept]))
    return results


def _keypoints_at(index: torch.Tensor, logits: torch.Tensor, nms_radius: int,
                  subpixel: bool) -> torch.Tensor:
    """(N, 2) x, y of flat pixel indices into the (H, W) ``logits``, refined when asked."""
    width = logits.shape[-1]
    keypoints = torch.stack([index % width, index // width], dim=1).to(logits.dtype)
    if subpixel and len(keypoints):
        keypoints = soft_argmax_refine(logits, keypoints, nms_radius)
    return keypoints
