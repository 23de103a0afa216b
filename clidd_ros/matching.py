"""Descriptor matching: dual-softmax (the paper's matcher) and mutual nearest neighbours.

S = d0 @ d1.T is produced in row blocks of about :data:`BLOCK_BYTES` each, so that every
pass over a block runs in cache. Up to :data:`KEEP_BYTES` the whole matrix is kept (one
product); beyond, each pass recomputes its block (bitwise the same product), so memory stays
O(block * N1) for any N. The scratch matrices are kept per thread between calls.

dual-softmax, with L = t S: one exponential per similarity gives both log-sum-exps. While
|L| <= :data:`UNSHIFTED_EXP_BOUND` (unit descriptors at t <= 30) they are plain sums,
r_i = log sum_j exp(L_ij) and c_j = log sum_i exp(L_ij); beyond, r_i = m_i + log sum_j
exp(L_ij - m_i) (m_i the row maximum) and, from the same exponentials weighted by
exp(m_i - max m), the column ones, exact in float32 while no column's largest logit lies more
than :data:`SHARED_EXP_RANGE` below the largest overall (otherwise the columns take a pass of
their own). Then log P = 2 L - r - c, which equals log(softmax_rows(L) * softmax_cols(L)).
With a threshold > 0 that same pass keeps the few entries whose row softmax exceeds
:data:`CANDIDATE_MARGIN` times it (P <= the row softmax, so no entry with P above the
threshold, and no rival of one, is missed), and the matches are the mutual best among them:
one pass over S instead of two. Without a threshold (or over :data:`CANDIDATE_BUDGET`
entries) a second pass computes log P everywhere.

Ties (equal scores, e.g. duplicate descriptors) go to the lowest index on both sides, as
torch.max and numpy.argmax break them. Scores are float32 (P about 1e-6 relative from its
float64 value), so two candidates whose scores differ by less, or a P that close to the
threshold, may fall the other way in another evaluation of the same formula.
"""
from __future__ import annotations

import threading

import numpy as np
import torch

METHODS = ("dual_softmax", "mnn")
BLOCK_BYTES = 4 << 20  # per block; 0.25-4 MiB measured on the 2-core EPYC VM: 4 fastest or equal
# The whole matrix up to 2048 x 2048 (one product instead of two); at 4096 x 4096 recomputing
# cached blocks measured faster than passes over a 64 MiB matrix out of cache.
KEEP_BYTES = 16 << 20
SHARED_EXP_RANGE = 60.0  # exp(-60) ~ 1e-26: a normal float32, its sums keep full precision
UNSHIFTED_EXP_BOUND = 30.0  # exp(+-30), and sums of 2^24 of them, are normal float32 numbers
# Candidates: row softmax above 0.9 x threshold (at most 1.1 / threshold per row); float32
# errors of P are ~1e-6 relative, far inside that margin.
CANDIDATE_MARGIN = 0.9
CANDIDATE_BUDGET = 4 << 20  # entries (~50 MiB); beyond, the dense second pass
LOG_P_SLACK = 1e-3  # log(P) / 2 this far below the threshold still competes (rounding)
RETAIN_BYTES = 16 << 20  # scratch matrices up to this size are kept per thread between calls


class _Workspace(threading.local):
    """Scratch matrices kept per thread between calls: a fresh 4 MiB one is paged in and cold
    in cache every call (measured ~1 ms of a 7 ms match at 1024 x 1024)."""

    def __init__(self):
        self._kept: dict[str, torch.Tensor] = {}

    def matrix(self, name: str, rows: int, cols: int) -> torch.Tensor:
        size = rows * cols
        if size * 4 > RETAIN_BYTES:
            return torch.empty(rows, cols)
        flat = self._kept.get(name)
        if flat is None or flat.numel() < size:
            flat = self._kept[name] = torch.empty(size)
        return flat[:size].view(rows, cols)


_WORKSPACE = _Workspace()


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
        self._kept = torch.mm(self.d0, self.d1t, out=_WORKSPACE.matrix("similarities", n0, n1)
                              ) if n0 * n1 * 4 <= keep_bytes else None
        if self._kept is None:
            self._scratch = _WORKSPACE.matrix("similarities", self.rows, n1)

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


def _log_sum_exps(similarities: _Similarities, threshold: float | None,
                  budget: int) -> tuple[torch.Tensor, torch.Tensor, _Candidates | None]:
    """Row and column log-sum-exps of L = t S, and, when ``threshold`` is given, the entries
    whose row softmax exceeds CANDIDATE_MARGIN * threshold (None when over ``budget``)."""
    candidates = _Candidates(budget, threshold) if threshold is not None else None
    exps = _WORKSPACE.matrix("exponentials", similarities.rows, similarities.shape[1])
    if similarities.bound <= UNSHIFTED_EXP_BOUND:
        return _unshifted_log_sum_exps(similarities, exps, candidates)
    return _shifted_log_sum_exps(similarities, exps, candidates)


def _unshifted_log_sum_exps(similarities: _Similarities, exps: torch.Tensor,
                            candidates: _Candidates | None):
    """|L| <= UNSHIFTED_EXP_BOUND: exp(L) needs no shift, so no row maximum and no weights."""
    row_lse = torch.empty(similarities.shape[0])
    col_sum = torch.zeros(similarities.shape[1])
    for start, logits in similarities.blocks():
        block_exp = torch.exp(logits, out=exps[:logits.shape[0]])
        row_sum = block_exp.sum(dim=1)
        if candidates is not None and not candidates.add(start, logits, block_exp, row_sum):
            candidates = None
        row_lse[start:start + len(row_sum)] = row_sum.log_()
        col_sum.add_(block_exp.sum(dim=0))
    return row_lse, col_sum.log_(), candidates


def _shifted_log_sum_exps(similarities: _Similarities, exps: torch.Tensor,
                          candidates: _Candidates | None):
    """Any |L|: each row's exponentials relative to its maximum, the columns' weighted by
    exp(m_i - max m) (a pass of their own for columns far below the rest)."""
    row_lse = torch.empty(similarities.shape[0])
    col_sum = torch.zeros(similarities.shape[1])
    # The shared column weights are exact when no column's maximum lies more than
    # SHARED_EXP_RANGE below the largest row maximum; |L| <= bound proves it without looking.
    col_max = None if 2 * similarities.bound <= SHARED_EXP_RANGE else torch.full(
        (similarities.shape[1],), float("-inf"))
    reference = float("-inf")  # the largest row maximum so far: the columns' common scale
    for start, logits in similarities.blocks():
        row_max = logits.amax(dim=1)
        block_exp = torch.sub(logits, row_max[:, None], out=exps[:logits.shape[0]]).exp_()
        row_sum = block_exp.sum(dim=1)
        if candidates is not None and not candidates.add(start, logits, block_exp, row_sum):
            candidates = None
        row_lse[start:start + len(row_max)] = row_max + row_sum.log_()
        block_reference = float(row_max.max())
        if block_reference > reference:
            col_sum.mul_(np.exp(reference - block_reference))
            reference = block_reference
        col_sum.add_((row_max - reference).exp_() @ block_exp)
        if col_max is not None:
            torch.maximum(col_max, logits.amax(dim=0), out=col_max)
    if col_max is None or float((reference - col_max).max()) <= SHARED_EXP_RANGE:
        return row_lse, col_sum.log_().add_(reference), candidates
    col_sum.zero_()  # some column far below the rest: its own maximum as the reference
    for _, logits in similarities.blocks():
        col_sum.add_(torch.sub(logits, col_max, out=exps[:logits.shape[0]]).exp_().sum(0))
    return row_lse, col_sum.log_().add_(col_max), candidates


class _Candidates:
    """The few entries of L whose row softmax exceeds CANDIDATE_MARGIN * threshold, collected
    during the log-sum-exp pass: P = softmax_rows * softmax_cols <= softmax_rows, so every
    entry with P > threshold is among them, and with it every rival a kept match must beat (a
    rival scores at least as high). At most ``budget`` entries, else ``add`` says no."""

    def __init__(self, budget: int, threshold: float):
        self.budget, self.count = budget, 0
        self.floor = CANDIDATE_MARGIN * threshold
        self.flat: list[np.ndarray] = []  # row-major positions
        self.logits: list[np.ndarray] = []

    def add(self, start: int, logits: torch.Tensor, block_exp: torch.Tensor,
            row_sum: torch.Tensor) -> bool:
        """Keep the entries of a block with exp / row_sum > floor; False when over budget."""
        # numpy: its comparison and flatnonzero are ~4x faster than torch's gt and nonzero.
        floor = (row_sum * self.floor).numpy()
        flat = np.flatnonzero(block_exp.numpy() > floor[:, None])
        self.count += len(flat)
        if self.count > self.budget:
            return False
        self.logits.append(logits.numpy().reshape(-1)[flat])
        flat += start * logits.shape[1]
        self.flat.append(flat)
        return True


def _dual_softmax_log_p(similarities: _Similarities, row_lse: torch.Tensor,
                        col_lse: torch.Tensor, mutual: _MutualBest) -> None:
    """Feed log(P) / 2 = L - r / 2 - c / 2 (L = t S) block by block into ``mutual`` (halving
    is exact in floating point, and saves a pass)."""
    row_half, col_half = row_lse.mul_(0.5), col_lse.mul_(0.5)
    for start, logits in similarities.blocks():
        half = logits.sub_(row_half[start:start + logits.shape[0], None]).sub_(col_half)
        mutual.add(start, half.numpy())


def _sparse_dual_softmax(candidates: _Candidates, row_lse: torch.Tensor, col_lse: torch.Tensor,
                         n1: int, threshold: float):
    """The dual-softmax matches among ``candidates``: the same float32 log(P) / 2 as the dense
    pass, entry by entry, so the same mutual argmax, ties and threshold."""
    rows, cols = np.divmod(np.concatenate(candidates.flat), n1)
    row_half, col_half = row_lse.mul_(0.5).numpy(), col_lse.mul_(0.5).numpy()
    half = np.concatenate(candidates.logits) - row_half[rows] - col_half[cols]
    # Only entries near or above the threshold can be, or beat, a kept match.
    near = np.flatnonzero(half >= np.float32(0.5 * np.log(threshold) - LOG_P_SLACK))
    rows, cols, half = rows[near], cols[near], half[near]
    row_first = _first_of_groups(np.lexsort((cols, -half, rows)), rows)  # best j, lowest j
    col_first = _first_of_groups(np.lexsort((rows, -half, cols)), cols)  # best i, lowest i
    col_best_row = np.full(n1, -1, np.int64)
    col_best_row[cols[col_first]] = rows[col_first]
    best_rows, best_cols = rows[row_first], cols[row_first]
    confidence = np.exp(2.0 * half[row_first])
    keep = (col_best_row[best_cols] == best_rows) & (confidence > threshold)
    return best_rows[keep], best_cols[keep], confidence[keep]


def _first_of_groups(order: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Positions (into ``keys``) of the first element of each run of equal keys in ``order``."""
    ordered = keys[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]]) if len(order) else order
    return order[starts]


def match(
    descriptors0,
    descriptors1,
    method: str = "dual_softmax",
    temperature: float = 20.0,
    threshold: float = 0.01,
    ratio: float | None = None,
    block: int | None = None,
    keep_bytes: int = KEEP_BYTES,
    candidate_budget: int = CANDIDATE_BUDGET,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match (N0, D) with (N1, D) descriptors -> (idx0, idx1, confidence) numpy arrays.

    dual_softmax: mutual argmax of P = softmax_rows(tS) * softmax_cols(tS) with P > threshold
    (t = temperature, S = cosine similarity); confidence = P.
    mnn: mutual nearest neighbours by cosine similarity, optional ``threshold`` on similarity
    (<= 0 disables) and Lowe ``ratio`` on distances; confidence = similarity.
    ``block``: rows of S per block (default: about BLOCK_BYTES); ``keep_bytes``: the largest
    S kept whole (0: always blocks, memory O(block * N1)); ``candidate_budget``: the most
    dual-softmax candidates kept (beyond, or with threshold <= 0, a second pass over S; 0
    forces it). Runs on the CPU (torch tensors on another device are copied).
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
    with torch.inference_mode():
        if method == "dual_softmax":
            sparse = threshold is not None and threshold > 0
            similarities = _Similarities(d0, d1, temperature, block, keep_bytes)
            row_lse, col_lse, candidates = _log_sum_exps(
                similarities, threshold if sparse else None, candidate_budget)
            if candidates is not None:
                return _sparse_dual_softmax(candidates, row_lse, col_lse, n1, threshold)
            mutual = _MutualBest(n0, n1)
            _dual_softmax_log_p(similarities, row_lse, col_lse, mutual)
            confidence = np.exp(2.0 * mutual.row_value)
            keep = mutual.mutual(similarities.rows) & (confidence > threshold)
        else:  # one pass: nothing to gain from keeping S
            similarities = _Similarities(d0, d1, 1.0, block, keep_bytes=0)
            mutual = _MutualBest(n0, n1)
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
