"""Torch description path: chunked == unfused, bounded peak memory, backend dispatch."""
from __future__ import annotations

from functools import partial

import pytest
import torch
from kernel_inputs import MAX_OFFSET, make_inputs

from clidd_ros.backends import resolve_backend
from clidd_ros.benchmarks.kernel import make_inputs as bench_inputs
from clidd_ros.benchmarks.measure import peak_bytes
from clidd_ros.kernels import describe, describe_torch, describe_unfused
from clidd_ros.model.config import VARIANTS, get_config

CPU = torch.device("cpu")


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_chunked_equals_unfused(variant):
    cfg = get_config(variant)
    inputs = make_inputs(cfg, batch=2, count=301)
    for normalize in (True, False):
        chunked = describe_torch(*inputs, max_offset=MAX_OFFSET, normalize=normalize,
                                 chunk_size=64)
        unfused = describe_unfused(*inputs, max_offset=MAX_OFFSET, normalize=normalize)
        assert chunked.shape == (2, 301, cfg.c_desc)
        torch.testing.assert_close(chunked, unfused, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("overrides", [{"predictor": "single"}, {"sampler": "shared"},
                                       {"predictor": "single", "sampler": "shared"}])
def test_chunked_equals_unfused_ablations(overrides):
    inputs = make_inputs(get_config("T64", **overrides), batch=2, count=100)
    torch.testing.assert_close(describe_torch(*inputs, max_offset=MAX_OFFSET, chunk_size=32),
                               describe_unfused(*inputs, max_offset=MAX_OFFSET),
                               atol=1e-5, rtol=1e-5)


def test_zero_keypoints():
    inputs = list(make_inputs(get_config("A48"), batch=2, count=0))
    assert describe_torch(*inputs).shape == (2, 0, 48)
    assert describe_unfused(*inputs).shape == (2, 0, 48)


def test_peak_bytes_counts_a_known_allocation():
    def allocate():
        big = torch.empty(1 << 20, dtype=torch.float32)  # 4 MiB
        del big
        return torch.empty(1 << 18, dtype=torch.float32)  # 1 MiB, still alive at the end
    peak = peak_bytes(allocate, CPU)
    assert 4 * 2**20 <= peak < 5 * 2**20


def test_chunked_peak_memory_is_bounded():
    """Peak of the chunked path barely grows with N; the unfused one grows with N."""
    peaks = {}
    for count in (4096, 16384):
        inputs, max_offset = bench_inputs("M64", count, (240, 320), CPU)
        with torch.no_grad():
            for name, fn in (("chunked", describe_torch), ("unfused", describe_unfused)):
                peaks[name, count] = peak_bytes(partial(fn, *inputs, max_offset=max_offset), CPU)
    output_growth = (16384 - 4096) * 64 * 4 * 2  # descriptors, before and after normalising
    assert peaks["chunked", 16384] <= peaks["chunked", 4096] + output_growth + 2**20
    assert peaks["unfused", 16384] >= 3 * peaks["unfused", 4096]
    assert peaks["chunked", 16384] * 4 <= peaks["unfused", 16384]


def test_auto_is_torch_on_cpu(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")  # the interpreter is opt-in, never "auto"
    assert resolve_backend("auto", CPU) == "torch"
    inputs = make_inputs(get_config("A48"), batch=1, count=17)
    torch.testing.assert_close(describe(*inputs, max_offset=MAX_OFFSET, backend="auto"),
                               describe_torch(*inputs, max_offset=MAX_OFFSET))


def test_triton_without_cuda_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    inputs = make_inputs(get_config("A48"), batch=1, count=4)
    with pytest.raises(RuntimeError, match="backend='triton' is unavailable.*CUDA"):
        describe(*inputs, backend="triton")


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend must be one of"):
        resolve_backend("cuda", CPU)
