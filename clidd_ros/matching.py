"""Descriptor matching: dual-softmax (the paper's matcher) and mutual nearest neighbours.

S = d0 @ d1.T is produced in row blocks of about :data:`BLOCK_BYTES` each, so that every
pass over a block runs in cache. Up to :data:`KEEP_BYTES` the whole matrix is kept (one
product); beyond, each pass recomputes its block (bitwise the same product), so memory stays
O(block * N1) for any N.

dual-softmax, with L = t S: one exponential per similarity gives both log-sum-exps,
r_i = m_i + log sum_j exp(L_ij - m_i) (m_i the row maximum) and, from the same exponentials
weighted by exp(m_i - max m), the column ones c_j; then log P = 2 L - r - c, which equals
log(softmax_rows(L) * softmax_cols(L)). The shared weights are exact in float32 while no
column's largest logit lies more than :data:`SHARED_EXP_RANGE` below the largest overall
(always for unit descriptors at t <= 30); otherwise the columns take a pass of their own.

Ties (equal scores, e.g. duplicate descriptors) go to the lowest index on both sides, as
torch.max and numpy.argmax break them. Scores are float32 (P about 1e-6 relative from its
float64 value), so two candidates whose scores differ by less, or a P that close to the
threshold, may fall the other way in another evaluation of the same formula.
"""
from __future__ import annotations

import numpy as np
import torch

METHODS = ("dual_softmax", "mnn")
BLOCK_BYTES = 4 << 20  # per block; 0.25-4 MiB measured on the 2-core EPYC VM: 4 fastest or equal
# The whole matrix up to 2048 x 2048 (one product instead of two); at 4096 x 4096 recomputing
# cached blocks measured faster than passes over a 64 MiB matrix out of cache.
KEEP_BYTES = 16 << 20
SHARED_EXP_RANGE = 60.0  # exp(-60) ~ 1e-26: a normal float32, its sums keep full precision


def _as_tensor(descriptors, name: str) -> torch.Tensor:
    tensor = torch.as_tensor(descriptors).cpu()
    if tensor.ndim != 2:
        raise ValueError(f"{name} must be (N, D), got shape {tuple(tensor.shape)}")
    return tensor.float()


class _Similarities:
    """Row blocks of ``scale * d0 @ d1.T``: one product kept whole when it fits
    ``keep_bytes``, otherwise recomputed into one scratch block by every pass."""

    def __init__(self, d0: torch.Tensor, d1: torch.Tensor, scale: float, block: int | None,
                 keep_bytes: int):
        # Scaling the (N0, D) factor costs D multiplies per row instead of N1.
        self.d0, self.d1t = (d0 * scale if scale != 1.0 else d0), d1.t()
        n0, n1 = self.shape = d0.shape[0], d1.shape[0]
        self.rows = max(1, min(n0, block or BLOCK_BYTES // (4 * n1)))
        self.bound = float(self.d0.norm(dim=1).max() * d1.norm(dim=1).max())  # >= |any value|
        self._kept = torch.mm(self.d0, self.d1t) if n0 * n1 * 4 <= keep_bytes else None
        if self._kept is None:
            self._scratch = torch.empty(self.rows, n1)

    def blocks(self):
        """(start, block) pairs; a block may be changed in place by the last pass only."""
        for start in range(0, self.shape[0], self.rows):
            rows = self.d0[start:start + self.rows]
            if self._kept is not None:
                yield start, self._kept[start:start + self.rows]
            else:
                yield start, torch.mm(rows, self.d1t, out=self._scratch[:len(rows)])


class _MutualBest:
    """Row and column argmax of a matrix given as row blocks (numpy: its argmax and
    reductions are vectorised where torch's reductions with indices are ~10x slower).

    Columns avoid a reduction with indices along the strided axis: each keeps its maximum and
    the first block that reached it; the first row of that block reaching it is searched only
    where several rows do (exact ties), otherwise it is the one row whose value equals it.
    """

    def __init__(self, n0: int, n1: int):
        self.row_best = np.empty(n0, np.int64)
        self.row_value = np.empty(n0, np.float32)
        self.col_value = np.full(n1, -np.inf, np.float32)
        self.col_block = np.zeros(n1, np.int64)
        self.col_first = np.full(n1, -1, np.int64)  # -1: one row of col_block reached it

    def add(self, start: int, scores: np.ndarray) -> None:
        stop = start + scores.shape[0]
        best = scores.argmax(axis=1)
        self.row_best[start:stop] = best
        self.row_value[start:stop] = np.take_along_axis(scores, best[:, None], axis=1)[:, 0]
        value = scores.max(axis=0)
        better = value > self.col_value  # ties stay with the earlier block
        if not better.any():
            return
        self.col_value[better] = value[better]
        self.col_block[better] = start
        self.col_first[better] = -1
        reached = scores == value
        if np.count_nonzero(reached) > scores.shape[1]:  # some column reached more than once
            tied = np.flatnonzero(better & (np.count_nonzero(reached, axis=0) > 1))
            self.col_first[tied] = start + reached[:, tied].argmax(axis=0)

    def mutual(self, block_rows: int) -> np.ndarray:
        best = self.row_best
        rows = np.arange(len(best))
        first = self.col_first[best]
        return ((self.row_value == self.col_value[best])
                & (self.col_block[best] == rows - rows % block_rows)
                & ((first < 0) | (first == rows)))


def _dual_softmax_log_p(similarities: _Similarities, mutual: _MutualBest) -> None:
    """Feed log(P) / 2 = L - r / 2 - c / 2 (L = t S) block by block into ``mutual`` (halving
    is exact in floating point, and saves a pass)."""
    n0, n1 = similarities.shape
    row_lse = torch.empty(n0)
    col_sum = torch.zeros(n1)
    # The shared column weights are exact when no column's maximum lies more than
    # SHARED_EXP_RANGE below the largest row maximum; |L| <= bound proves it without looking.
    col_max = None if 2 * similarities.bound <= SHARED_EXP_RANGE else torch.full(
        (n1,), float("-inf"))
    reference = float("-inf")  # the largest row maximum so far: the columns' common scale
    exps = torch.empty(similarities.rows, n1)
    for start, logits in similarities.blocks():
        row_max = logits.amax(dim=1)
        block_exp = torch.sub(logits, row_max[:, None], out=exps[:logits.shape[0]]).exp_()
        row_lse[start:start + len(row_max)] = row_max + block_exp.sum(dim=1).log()
        block_reference = float(row_max.max())
        if block_reference > reference:
            col_sum.mul_(np.exp(reference - block_reference))
            reference = block_reference
        col_sum.add_((row_max - reference).exp_() @ block_exp)
        if col_max is not None:
            torch.maximum(col_max, logits.amax(dim=0), out=col_max)
    if col_max is None or float((reference - col_max).max()) <= SHARED_EXP_RANGE:
        col_lse = col_sum.log_().add_(reference)
    else:  # some column far below the rest: its own maximum as the reference
        col_sum.zero_()
        for _, logits in similarities.blocks():
            col_sum.add_(torch.sub(logits, col_max, out=exps[:logits.shape[0]]).exp_().sum(0))
        col_lse = col_sum.log_().add_(col_max)
    row_half, col_half = row_lse.mul_(0.5), col_lse.mul_(0.5)
    for start, logits in similarities.blocks():
        half = logits.sub_(row_half[start:start + logits.shape[0], None]).sub_(col_half)
        mutual.add(start, half.numpy())


def match(
    descriptors0,
    descriptors1,
    method: str = "dual_softmax",
    temperature: float = 20.0,
    threshold: float = 0.01,
    ratio: float | None = None,
    block: int | None = None,
    keep_bytes: int = KEEP_BYTES,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match (N0, D) with (N1, D) descriptors -> (idx0, idx1, confidence) numpy arrays.

    dual_softmax: mutual argmax of P = softmax_rows(tS) * softmax_cols(tS) with P > threshold
    (t = temperature, S = cosine similarity); confidence = P.
    mnn: mutual nearest neighbours by cosine similarity, optional ``threshold`` on similarity
    (<= 0 disables) and Lowe ``ratio`` on distances; confidence = similarity.
    ``block``: rows of S per block (default: about BLOCK_BYTES); ``keep_bytes``: the largest
    S kept whole (0: always blocks, memory O(block * N1)). Runs on the CPU (torch tensors on
    another device are copied).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    d0 = _as_tensor(descriptors0, "descriptors0")
    d1 = _as_tensor(descriptors1, "descriptors1")
    if d0.shape[1] != d1.shape[1]:
        raise ValueError(f"descriptor dimensions differ: {d0.shape[1]} vs {d1.shape[1]}")
    n0, n1 = d0.shape[0], d1.shape[0]
    if n0 == 0 or n1 == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.float32)
    mutual = _MutualBest(n0, n1)
    with torch.inference_mode():
        if method == "dual_softmax":
            similarities = _Similarities(d0, d1, temperature, block, keep_bytes)
            _dual_softmax_log_p(similarities, mutual)
            confidence = np.exp(2.0 * mutual.row_value)
            keep = mutual.mutual(similarities.rows) & (confidence > threshold)
        else:  # one pass: nothing to gain from keeping S
            similarities = _Similarities(d0, d1, 1.0, block, keep_bytes=0)
            second = np.empty(n0, np.float32) if ratio is not None and n1 >= 2 else None
            for start, scores in similarities.blocks():
                if second is not None:
                    top = scores.topk(2, dim=1).values[:, 1]
                    second[start:start + len(top)] = top.numpy()
                mutual.add(start, scores.numpy())
            confidence = mutual.row_value
            keep = mutual.mutual(similarities.rows)
            if threshold is not None and threshold > 0:
                keep &= confidence > threshold
            if second is not None:
                keep &= _ratio_passes(confidence, second, ratio)
    idx0 = np.flatnonzero(keep)
    return idx0, mutual.row_best[idx0], confidence[idx0].astype(np.float32)


def _ratio_passes(first: np.ndarray, second: np.ndarray, ratio: float) -> np.ndarray:
    """Lowe's test on Euclidean distances of unit vectors: d1st < ratio * d2nd."""
    def distance(similarity):
        return np.sqrt(np.maximum(2.0 - 2.0 * similarity, 0.0))
    return distance(first) < ratio * distance(second)
