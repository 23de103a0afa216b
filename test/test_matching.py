"""Dual-softmax and MNN matching: blocked equals naive, ties, bounded memory, edge cases."""
from __future__ import annotations

import itertools
import os
import subprocess
import sys
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from clidd_ros import match

REPO = Path(__file__).resolve().parents[1]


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


def naive_mnn(d0, d1):
    s = torch.from_numpy(d0) @ torch.from_numpy(d1).t()
    best1, best0 = s.argmax(1), s.argmax(0)
    idx0 = torch.arange(len(d0))
    keep = best0[best1] == idx0
    return idx0[keep].numpy(), best1[keep].numpy(), s[idx0, best1][keep].numpy()


def _assert_same(got, want):
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("keep_bytes, block", [(16 << 20, None), (0, None), (0, 37), (0, 1)])
def test_kept_and_recomputed_blocks_equal_naive(keep_bytes, block):
    """One kept product and blocks recomputed per pass (any block height) give the same."""
    rng = np.random.default_rng(7)
    d0 = _unit(rng, 700, 48)
    d1 = _unit(rng, 650, 48)
    d1[:500] = d0[rng.permutation(700)[:500]] + 0.15 * _unit(rng, 500, 48)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    for method, naive in (("dual_softmax", naive_dual_softmax), ("mnn", naive_mnn)):
        got = match(d0, d1, method=method, block=block, keep_bytes=keep_bytes)
        _assert_same(got, naive(d0, d1))
        assert len(got[0]) > 300


@pytest.mark.parametrize("method", ["dual_softmax", "mnn"])
@pytest.mark.parametrize("block", [None, 1, 2])
def test_ties_go_to_the_lowest_index(method, block):
    """Duplicate descriptors give exactly equal scores: the first row (column) wins, within a
    block and across blocks, as torch.argmax breaks them in the naive matchers."""
    rng = np.random.default_rng(5)
    x, y, z = _unit(rng, 3, 16)
    d0 = np.stack([z, x, x, y, y])
    d1 = np.stack([y, x, y, x])
    got = match(d0, d1, method=method, block=block, threshold=0.0)
    np.testing.assert_array_equal(got[0], [1, 3])
    np.testing.assert_array_equal(got[1], [1, 0])
    naive = naive_mnn if method == "mnn" else partial(naive_dual_softmax, threshold=0.0)
    _assert_same(got, naive(d0, d1))


def test_high_temperature_far_columns_equal_naive():
    """At t = 200 some columns' best logits lie so far below the best overall (> 104) that
    their exponentials on one shared scale would underflow float32: still equal to naive."""
    rng = np.random.default_rng(11)
    d0 = _unit(rng, 400, 32)
    d1 = np.concatenate([d0[:300] + 0.05 * _unit(rng, 300, 32), _unit(rng, 100, 32)])
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    logits = 200.0 * d0 @ d1.T
    assert (logits.max() - logits.max(axis=0)).max() > 110  # the case this test is about
    _assert_same(match(d0, d1, temperature=200.0, threshold=0.0),
                 naive_dual_softmax(d0, d1, temperature=200.0, threshold=0.0))


@pytest.mark.parametrize("temperature", [10.0, 20.0, 50.0])  # 50: the shifted exponentials
@pytest.mark.parametrize("threshold", [0.001, 0.01, 0.3])
@pytest.mark.parametrize("block", [None, 13])
def test_candidates_give_the_dense_matches(temperature, threshold, block):
    """With a threshold the matches come from the entries kept in the one pass; the dense
    second pass (forced by a zero candidate budget) and the naive matrix give the same."""
    rng = np.random.default_rng(int(temperature * 1000 * threshold))
    d0 = _unit(rng, 500, 32)
    d1 = np.concatenate([d0[rng.permutation(500)[:400]] + 0.3 * _unit(rng, 400, 32),
                         _unit(rng, 80, 32), d0[:20]])  # exact duplicates: ties
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    got = match(d0, d1, temperature=temperature, threshold=threshold, block=block)
    dense = match(d0, d1, temperature=temperature, threshold=threshold, block=block,
                  candidate_budget=0)
    _assert_same(got, dense)
    _assert_same(got, naive_dual_softmax(d0, d1, temperature, threshold))
    assert len(got[0]) > 50


def test_candidate_ties_go_to_the_lowest_index():
    """The duplicate-descriptor case of test_ties_go_to_the_lowest_index, with a threshold
    (candidates) rather than without (the dense pass)."""
    rng = np.random.default_rng(5)
    x, y, z = _unit(rng, 3, 16)
    d0 = np.stack([z, x, x, y, y])
    d1 = np.stack([y, x, y, x])
    got = match(d0, d1, temperature=20.0, threshold=1e-9)
    np.testing.assert_array_equal(got[0], [1, 3])
    np.testing.assert_array_equal(got[1], [1, 0])


PEAK_SCRIPT = """
import resource, sys
import numpy as np
from clidd_ros import match

def unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)

rng = np.random.default_rng(0)
d0 = unit(rng.normal(size=(16384, 64)).astype(np.float32))
perm = rng.permutation(16384)
d1 = unit(d0[perm] + 0.02 * unit(rng.normal(size=(16384, 64)).astype(np.float32)))
match(d0[:64], d1[:64])  # imports and first-call allocations before the baseline
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
idx0, idx1, _ = match(d0, d1, method=sys.argv[1])
grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
print(grown, (perm[idx1] == idx0).mean(), len(idx0))
"""


@pytest.mark.parametrize("method", ["dual_softmax", "mnn"])
def test_16k_is_block_bounded(method):
    """16,384 x 16,384: the peak resident memory of a fresh process grows by far less than
    the 1 GiB similarity matrix (only row blocks of it are ever allocated)."""
    out = subprocess.run([sys.executable, "-c", PEAK_SCRIPT, method], capture_output=True,
                         text=True, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    grown_kib, correct, count = out.stdout.split()
    assert int(grown_kib) < 64 * 1024, f"peak RSS grew by {int(grown_kib) // 1024} MiB"
    assert float(correct) > 0.99 and int(count) > 16000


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


def _fixture_bag_descriptors():
    """A48 descriptors (1024 keypoints, the nodes' default) of every raw image of every
    fixture bag, per topic."""
    from clidd_ros.bagio.reader import IMAGE, open_bag
    from clidd_ros.extractor import Extractor
    from msg_adapters import image_msg_to_extractor_input

    extractor = Extractor("A48", device="cpu", backend="torch", max_keypoints=1024)
    streams = {}
    for bag in sorted(path for path in (REPO / "bags").iterdir() if path.is_dir()):
        with open_bag(bag) as reader:
            topics = [name for name, topic in reader.topics().items() if topic.msgtype == IMAGE]
            for conn, _, raw in reader.messages(reader.connections_for(topics)):
                image = image_msg_to_extractor_input(reader.deserialize(raw, conn.msgtype))
                streams.setdefault((bag.name, conn.topic), []).append(
                    np.asarray(extractor(image).descriptors))
    return streams


def test_fixture_bags_match_as_naive():
    """Consecutive frames of every image topic of every fixture bag, and the cameras of one
    bag against each other frame by frame: exactly the naive full-matrix matches."""
    streams = _fixture_bag_descriptors()
    pairs = [(s[i], s[i + 1]) for s in streams.values() for i in range(len(s) - 1)]
    for (bag0, stream0), (bag1, stream1) in itertools.combinations(streams.items(), 2):
        if bag0[0] == bag1[0]:
            pairs += list(zip(stream0, stream1, strict=True))
    assert {bag for bag, _ in streams} == {"planar_flight", "rig_room", "stereo_room",
                                           "textured_room"}
    matched = 0
    for d0, d1 in pairs:
        for method, naive in (("dual_softmax", naive_dual_softmax), ("mnn", naive_mnn)):
            got = match(d0, d1, method=method, threshold=0.01 if method != "mnn" else 0.0)
            _assert_same(got, naive(d0, d1))
            matched += len(got[0])
    assert matched > 50_000
