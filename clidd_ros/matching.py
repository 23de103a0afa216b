"""Descriptor matching: dual-softmax (the paper's matcher) and mutual nearest neighbours.

Both run over row blocks of the similarity matrix, so memory stays O(block * N1) for any N:
dual-softmax takes two passes (row / column log-sum-exp first, then the mutual argmax of
P = exp(2 t S - lse_row - lse_col)), which equals softmax_r(tS) * softmax_c(tS) exactly.
"""
from __future__ import annotations

import numpy as np
import torch

METHODS = ("dual_softmax", "mnn")
DEFAULT_BLOCK = 2048


def _as_tensor(descriptors, name: str) -> torch.Tensor:
    tensor = torch.as_tensor(descriptors)
    if tensor.ndim != 2:
        raise ValueError(f"{name} must be (N, D), got shape {tuple(tensor.shape)}")
    return tensor.float()


def _blocks(n: int, block: int):
    return ((s, min(s + block, n)) for s in range(0, n, block))


def _mutual_best(score_block, n0: int, n1: int, block: int, device):
    """Row-wise and column-wise argmax of a matrix given block by block of rows."""
    row_best = torch.empty(n0, dtype=torch.long, device=device)
    row_value = torch.empty(n0, device=device)
    col_value = torch.full((n1,), float("-inf"), device=device)
    col_best = torch.zeros(n1, dtype=torch.long, device=device)
    for start, stop in _blocks(n0, block):
        scores = score_block(start, stop)
        row_value[start:stop], row_best[start:stop] = scores.max(dim=1)
        value, index = scores.max(dim=0)
        better = value > col_value
        col_value = torch.where(better, value, col_value)
        col_best = torch.where(better, index + start, col_best)
    mutual = col_best[row_best] == torch.arange(n0, device=device)
    return row_best, row_value, mutual


def dual_softmax_lse(d0: torch.Tensor, d1: torch.Tensor, temperature: float, block: int):
    """Row and column log-sum-exp of temperature * d0 @ d1.T, computed block by block."""
    row_lse = torch.empty(d0.shape[0], device=d0.device)
    col_lse = torch.full((d1.shape[0],), float("-inf"), device=d0.device)
    for start, stop in _blocks(d0.shape[0], block):
        logits = temperature * (d0[start:stop] @ d1.t())
        row_lse[start:stop] = torch.logsumexp(logits, dim=1)
        col_lse = torch.logaddexp(col_lse, torch.logsumexp(logits, dim=0))
    return row_lse, col_lse


def match(
    descriptors0,
    descriptors1,
    method: str = "dual_softmax",
    temperature: float = 20.0,
    threshold: float = 0.01,
    ratio: float | None = None,
    block: int = DEFAULT_BLOCK,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match (N0, D) with (N1, D) descriptors -> (idx0, idx1, confidence) numpy arrays.

    dual_softmax: mutual argmax of P = softmax_rows(tS) * softmax_cols(tS) with P > threshold
    (t = temperature, S = cosine similarity); confidence = P.
    mnn: mutual nearest neighbours by cosine similarity, optional ``threshold`` on similarity
    (<= 0 disables) and Lowe ``ratio`` on distances; confidence = similarity.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    d0 = _as_tensor(descriptors0, "descriptors0")
    d1 = _as_tensor(descriptors1, "descriptors1").to(d0.device)
    if d0.shape[1] != d1.shape[1]:
        raise ValueError(f"descriptor dimensions differ: {d0.shape[1]} vs {d1.shape[1]}")
    empty = (np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.float32))
    n0, n1 = d0.shape[0], d1.shape[0]
    if n0 == 0 or n1 == 0:
        return empty
    with torch.inference_mode():
        if method == "dual_softmax":
            row_lse, col_lse = dual_softmax_lse(d0, d1, temperature, block)

            def score_block(start, stop):
                logits = 2.0 * temperature * (d0[start:stop] @ d1.t())
                return logits - row_lse[start:stop, None] - col_lse[None, :]

            best, log_p, mutual = _mutual_best(score_block, n0, n1, block, d0.device)
            confidence = log_p.exp()
            keep = mutual & (confidence > threshold)
        else:
            best, confidence, mutual = _mutual_best(
                lambda start, stop: d0[start:stop] @ d1.t(), n0, n1, block, d0.device)
            keep = mutual
            if threshold is not None and threshold > 0:
                keep &= confidence > threshold
            if ratio is not None:
                keep &= _ratio_test(d0, d1, ratio, block)
    idx0 = torch.nonzero(keep).flatten()
    return (idx0.cpu().numpy().astype(np.int64), best[idx0].cpu().numpy().astype(np.int64),
            confidence[idx0].cpu().numpy().astype(np.float32))


def _ratio_test(d0: torch.Tensor, d1: torch.Tensor, ratio: float, block: int) -> torch.Tensor:
    """Lowe's test on Euclidean distances of unit vectors: d1st < ratio * d2nd."""
    keep = torch.ones(d0.shape[0], dtype=torch.bool, device=d0.device)
    if d1.shape[0] < 2:
        return keep
    for start, stop in _blocks(d0.shape[0], block):
        top = (d0[start:stop] @ d1.t()).topk(2, dim=1).values
        dist = torch.sqrt((2.0 - 2.0 * top).clamp_min(0.0))
        keep[start:stop] = dist[:, 0] < ratio * dist[:, 1]
    return keep
