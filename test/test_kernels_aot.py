"""The fused kernels compiled ahead of time for sm_90 (H100) and sm_87 (Jetson Orin), on the CPU.

`clidd-bench kernel --aot` runs as CI runs it: a fresh process without TRITON_INTERPRET,
compiling every configuration the autotuner keeps for every variant into a fresh cache. The
pruning rules themselves are checked without compiling.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

from clidd_ros.model.config import VARIANTS, get_config

# Not imported here: test_kernels_triton.py must be the first to import triton in the
# process, under TRITON_INTERPRET=1 (pytest collects every test module before any runs).
pytestmark = pytest.mark.skipif(importlib.util.find_spec("triton") is None,
                                reason="triton is not installed")

H100_SHARED = 232448  # bytes per block, the opt-in maximum


def run_aot(*args: str, code: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("TRITON_INTERPRET",
                                                           "TRITON_CACHE_DIR")}
    env.setdefault("TRITON_DEFAULT_FP_FUSION", "1")  # triton 3.9's default, without its warning
    command = ["-m", "clidd_ros.tools.bench_cli", "kernel", "--aot", *args]
    if code is not None:  # a patched kernel module, then the same command line
        command = ["-c", f"{code}\nfrom clidd_ros.tools.bench_cli import main\n"
                         f"raise SystemExit(main({command[2:]!r}))"]
    return subprocess.run([sys.executable, *command], env=env, capture_output=True, text=True,
                          timeout=1500)


def rows(output: str) -> list[dict[str, str]]:
    lines = [line for line in output.splitlines() if line.strip()]
    header = lines[0].split()
    table = []
    for line in lines[1:]:
        if line.startswith("triton "):
            break
        cells = line.split("  ")
        cells = [cell.strip() for cell in cells if cell.strip()]
        table.append(dict(zip(header, cells, strict=False)))
    return table


@pytest.mark.timeout(1800)
def test_every_kept_config_of_every_variant_fits_sm90_and_sm87():
    """No kept config over the H100's 227 KB or Orin's 163 KB of shared memory per block, no
    spilled register; so every variant has configs that compile and launch on both, and the
    shared-memory estimate the run-time pruning uses is an upper bound of every one."""
    done = run_aot()
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    table = rows(done.stdout)
    for variant in VARIANTS:
        for kernel in ("offsets", "descriptor"):
            for target in ("sm_90", "sm_87"):
                kept = [row for row in table if variant in row["variants"].split("/")
                        and row["kernel"] == kernel and row["target"] == target]
                assert kept and all(row["fits"] == "yes" for row in kept), (variant, kernel)
    for row in table:
        assert int(row["spilled_B"]) == 0
        assert int(row["shared_B"]) <= int(row["estimate_B"]) <= int(row["limit_B"]), row
    assert "every kept config fits" in done.stdout.splitlines()[-1]


@pytest.mark.timeout(600)
def test_a_config_that_spills_fails_the_check():
    """U128 with a 32 x 64 tile on 4 warps (the clipping's tile budget raised to allow it)
    spills registers on sm_90: the check prints the row and exits 1."""
    done = run_aot("--variants", "U128", "--targets", "sm_90", code=(
        "import clidd_ros.kernels.triton_ops as ops\n"
        "ops.TILE_PER_THREAD = 16\n"
        "ops.DESCRIPTOR_CONFIGS = (ops.Blocks(32, 1, 64, 4),)\n"
        "ops.OFFSETS_CONFIGS = (ops.Blocks(32, 1, 32, 4),)"))
    assert done.returncode == 1, done.stdout + done.stderr
    (descriptor,) = [row for row in rows(done.stdout) if row["kernel"] == "descriptor"]
    assert descriptor["config"] == "K=32 M=1 C1=32 C2=64 C3=64 warps=4 stages=1"
    assert int(descriptor["spilled_B"]) > 0 and descriptor["fits"] == "NO"
    assert done.stdout.splitlines()[-1].endswith("1 kept configs do not fit")


def test_refuses_to_run_under_the_interpreter():
    env = {**os.environ, "TRITON_INTERPRET": "1"}
    done = subprocess.run([sys.executable, "-m", "clidd_ros.tools.bench_cli", "kernel", "--aot"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "unset TRITON_INTERPRET" in done.stderr


def test_pruning_drops_configs_over_the_shared_memory_and_keeps_stages_apart():
    """Six pipeline stages of U128's 64 x 32 tile need more shared memory than an H100 has
    (the autotuner would compile it, then fail to launch it): pruned before compiling.
    Configs that differ only in their stages are two configs."""
    import clidd_ros.kernels.triton_ops as ops
    cfg = get_config("U128")
    clip = ops._descriptor_config_blocks(cfg.channels, cfg.m)
    configs = ops._autotune_configs((ops.Blocks(64, 1, 32, 8, 1), ops.Blocks(64, 1, 32, 8, 2),
                                     ops.Blocks(64, 1, 32, 8, 6)), offsets=False)
    kept = ops.clip_configs(configs, clip, "descriptor", 4, 128, H100_SHARED)
    assert [(c.kwargs["BLOCK_K"], c.num_stages) for c in kept] == [(64, 1), (64, 2)]
    wide = ops.shared_memory_estimate("descriptor", clip(configs[2]), 6, 4, 128)
    assert wide > H100_SHARED
    def described(kept):
        return [(tuple(c.kwargs.items()), c.num_warps, c.num_stages) for c in kept]
    assert described(ops.clip_configs(configs, clip, "descriptor", 4, 128, None)) == \
        described(ops.clip_configs(configs, clip, "descriptor", 4, 128, 1 << 40))
    # Nothing fits a tiny device: the smallest stays, so the autotuner still has one.
    (smallest,) = ops.clip_configs(configs, clip, "descriptor", 4, 128, 1024)
    assert smallest.num_stages == 1
