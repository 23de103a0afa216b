"""Dual-softmax and MNN matching: chunked equals naive, bounded memory, edge cases."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from clidd_ros import match


def _unit(rng, n, d):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def naive_dual_softmax(d0, d1, temperature=20.0, threshold=0.01):
    s = torch.from_numpy(d0) @ torch.from_numpy(d1).t() * temperature
    p = s.softmax(0) * s.softmax(1)
    best1 = p.argmax(1)
    best0 = p.argmax(0)
    idx0 = torch.arange(len(d0))
    keep = (best0[best1] == idx0) & (p[idx0, best1] > threshold)
    return idx0[keep].numpy(), best1[keep].numpy(), p[idx0, best1][keep].numpy()


@pytest.mark.parametrize("n0, n1, block", [(300, 257, 64), (100, 400, 7), (1, 5, 1)])
def test_chunked_dual_softmax_equals_naive(n0, n1, block):
    rng = np.random.default_rng(n0)
    d0 = _unit(rng, n0, 32)
    d1 = np.concatenate([d0[: min(n0, n1)] + 0.1 * _unit(rng, min(n0, n1), 32),
                         _unit(rng, max(0, n1 - n0), 32)])
    d1 = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    got = match(d0, d1, block=block)
    want = naive_dual_softmax(d0, d1)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=1e-4, atol=1e-6)
    assert len(got[0]) > 0


def test_dual_softmax_16k_is_block_bounded():
    """16,384 x 16,384 with a 1,024-row block: never more than block x N1 similarities live."""
    rng = np.random.default_rng(0)
    d0 = _unit(rng, 16384, 64)
    perm = rng.permutation(16384)
    d1 = d0[perm] + 0.02 * _unit(rng, 16384, 64)
    largest = []
    original = torch.Tensor.__matmul__

    def spy(a, b):
        out = original(a, b)
        largest.append(out.numel())
        return out

    torch.Tensor.__matmul__ = spy
    try:
        idx0, idx1, conf = match(d0, d1, block=1024)
    finally:
        torch.Tensor.__matmul__ = original
    assert max(largest) <= 1024 * 16384
    assert (perm[idx1] == idx0).mean() > 0.99 and len(idx0) > 16000


def test_mnn_ratio_and_threshold():
    rng = np.random.default_rng(3)
    d0 = _unit(rng, 200, 16)
    d1 = d0 + 0.05 * _unit(rng, 200, 16)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    idx0, idx1, sim = match(d0, d1, method="mnn")
    np.testing.assert_array_equal(idx0, idx1)
    assert len(match(d0, d1, method="mnn", threshold=0.9999)[0]) < len(idx0)
    strict = match(d0, d1, method="mnn", ratio=0.3)[0]
    assert 0 < len(strict) <= len(idx0)


def test_edge_cases():
    rng = np.random.default_rng(4)
    empty = match(np.zeros((0, 8), np.float32), _unit(rng, 5, 8))
    assert [a.shape for a in empty] == [(0,), (0,), (0,)]
    assert empty[0].dtype == np.int64 and empty[2].dtype == np.float32
    with pytest.raises(ValueError, match="dimensions differ"):
        match(_unit(rng, 3, 8), _unit(rng, 3, 16))
    with pytest.raises(ValueError, match="method"):
        match(_unit(rng, 3, 8), _unit(rng, 3, 8), method="lightglue")
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        match(np.zeros(8, np.float32), _unit(rng, 3, 8))
