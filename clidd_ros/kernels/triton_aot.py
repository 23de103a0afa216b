"""Ahead-of-time fit check of the fused kernels, on a CPU: no GPU needed.

For every variant and both kernels it takes the configurations the autotuner would try on a
target GPU (``triton_ops.OFFSETS_CONFIGS`` / ``DESCRIPTOR_CONFIGS`` clipped to the variant's
shapes and pruned by the shared-memory estimate against the target's limit, exactly as at
run time), compiles each with ``triton.compile`` for that target (ptxas included) and reads
from the binary the registers, spilled bytes and shared memory. A kept configuration must fit
the target's shared memory per block and spill nothing; `clidd-bench kernel --aot` prints the
table and exits 1 otherwise.

Targets: sm_90 (H100 / H200, 227 KB per block) and sm_87 (Jetson AGX Orin, 163 KB). The
kernels are compiled with the argument types a launch passes (pointers 16-byte aligned,
integers never specialised) into a fresh triton cache: nothing is reused across runs.
"""
from __future__ import annotations

import contextlib
import io
import multiprocessing
import os
import re
import tempfile
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import torch

from ..model.config import VARIANTS, get_config
from . import triton_ops as ops


@dataclass(frozen=True)
class Target:
    name: str
    capability: int
    max_shared: int  # bytes per block (the opt-in maximum, what triton checks at launch)


TARGETS = (Target("sm_90", 90, 232448), Target("sm_87", 87, 166912))
TARGET_NAMES = tuple(target.name for target in TARGETS)
_POINTERS = {"f1", "f2", "f3", "kp_ptr", "off_ptr", "w_ptr", "b_ptr", "out_ptr"}
_FLOATS = {"scale_x", "scale_y", "max_offset"}


@dataclass(frozen=True)
class Job:
    """One compilation: a kernel of some variants' shapes, one configuration, one target."""

    variants: tuple[str, ...]
    kernel: str  # "offsets" or "descriptor"
    blocks: tuple[tuple[str, int], ...]
    num_warps: int
    num_stages: int
    target: Target
    constants: tuple[tuple[str, object], ...]
    dtype: str  # the feature maps' triton type: fp32 or fp16
    estimate: int

    @property
    def config(self) -> str:
        sizes = " ".join(f"{name.removeprefix('BLOCK_')}={value}" for name, value in self.blocks)
        return f"{sizes} warps={self.num_warps} stages={self.num_stages}"


@dataclass(frozen=True)
class Fit:
    """What ptxas and triton report for one Job."""

    job: Job
    registers: int | None
    spilled_bytes: int | None  # spill stores + spill loads
    shared: int | None
    seconds: float
    error: str | None = None

    @property
    def fits(self) -> bool:
        return (self.error is None and self.shared <= self.job.target.max_shared
                and self.spilled_bytes == 0)


def _signature(kernel: str, dtype: str) -> dict[str, str]:
    fn = ops._offsets_kernel if kernel == "offsets" else ops._descriptor_kernel
    signature = {}
    for name in fn.arg_names:
        if name in ("f1", "f2", "f3"):
            signature[name] = f"*{dtype}"
        elif name == "w_ptr" and kernel == "descriptor":
            signature[name] = f"*{dtype}"  # the aggregation weight follows the maps' dtype
        elif name in _POINTERS:
            signature[name] = "*fp32"
        elif name in _FLOATS:
            signature[name] = "fp32"
        elif name[0].isupper():
            signature[name] = "constexpr"
        else:
            signature[name] = "i32"
    return signature


def jobs(variants: Iterable[str] = VARIANTS, targets: Sequence[Target] = TARGETS,
         dtype: torch.dtype = torch.float32) -> list[Job]:
    """Every compilation the autotuner may need for these variants on these targets;
    variants with the same head shapes share their jobs."""
    element_bytes = torch.tensor([], dtype=dtype).element_size()
    type_name = {torch.float32: "fp32", torch.float16: "fp16"}[dtype]
    precision = "tf32x3"  # the GPU default for fp32 products (fp16 maps use fp16 products)
    found: dict[tuple, Job] = {}
    for variant in variants:
        cfg = get_config(variant)
        plan = ops.launch_plan(cfg.channels, cfg.m, cfg.c_desc, cfg.offset_sets, 3, True,
                               True, True, precision)
        kernels = (
            ("offsets", ops.OFFSETS_CONFIGS,
             ops._offsets_config_blocks(cfg.channels, cfg.offset_sets * cfg.m * 2),
             plan.offsets, 0),
            ("descriptor", ops.DESCRIPTOR_CONFIGS,
             ops._descriptor_config_blocks(cfg.channels, cfg.m), plan.descriptor,
             plan.descriptor["D_PAD"]))
        for kernel, blocks, clip, constants, d_pad in kernels:
            configs = ops._autotune_configs(blocks, offsets=kernel == "offsets")
            for target in targets:
                for config in ops.clip_configs(configs, clip, kernel, element_bytes, d_pad,
                                               target.max_shared):
                    key = (kernel, tuple(sorted(config.kwargs.items())), config.num_warps,
                           config.num_stages, target, tuple(sorted(constants.items())))
                    if key in found:
                        job = found[key]
                        found[key] = Job(**{**job.__dict__,
                                            "variants": (*job.variants, cfg.name)})
                        continue
                    found[key] = Job(
                        (cfg.name,), kernel, tuple(config.kwargs.items()), config.num_warps,
                        config.num_stages, target, tuple(constants.items()), type_name,
                        ops.shared_memory_estimate(kernel, config.kwargs, config.num_stages,
                                                   element_bytes, d_pad))
    return list(found.values())


_PTXAS_REGISTERS = re.compile(r"Used (\d+) registers")
_PTXAS_SPILLS = re.compile(r"(\d+) bytes spill stores, (\d+) bytes spill loads")


def compile_job(job: Job) -> Fit:
    """Compile one job for its target (CPU only) and read its resources."""
    import triton
    from triton import knobs
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    fn = ops._offsets_kernel if job.kernel == "offsets" else ops._descriptor_kernel
    signature = _signature(job.kernel, job.dtype)
    attrs = {(index,): [["tt.divisibility", 16]]
             for index, name in enumerate(fn.arg_names) if name in _POINTERS}
    source = ASTSource(fn=fn, signature=signature, attrs=attrs,
                       constexprs={**dict(job.constants), **dict(job.blocks)})
    started = time.perf_counter()
    log = io.StringIO()
    try:
        with knobs.nvidia.scope(), contextlib.redirect_stdout(log):
            knobs.nvidia.dump_ptxas_log = True  # ptxas -v: registers and spills
            compiled = triton.compile(
                source, target=GPUTarget("cuda", job.target.capability, 32),
                options={"num_warps": job.num_warps, "num_stages": job.num_stages})
    except Exception as exc:  # a compile error is a finding, reported in its row
        return Fit(job, None, None, None, time.perf_counter() - started,
                   f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    text = log.getvalue()
    registers = _PTXAS_REGISTERS.search(text)
    spills = _PTXAS_SPILLS.search(text)
    if registers is None or spills is None:
        return Fit(job, None, None, compiled.metadata.shared, time.perf_counter() - started,
                   "no ptxas report (was the kernel taken from a cache?)")
    return Fit(job, int(registers.group(1)), int(spills.group(1)) + int(spills.group(2)),
               compiled.metadata.shared, time.perf_counter() - started)


def check(job_list: Sequence[Job], workers: int | None = None) -> list[Fit]:
    """Compile every job (in ``workers`` processes, default: one per CPU) into a fresh cache."""
    if ops.INTERPRETED:
        raise RuntimeError("the AOT check compiles the kernels: run it without "
                           "TRITON_INTERPRET=1")
    workers = max(1, min(workers or os.cpu_count() or 1, len(job_list) or 1))
    saved = os.environ.get("TRITON_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="clidd-aot-") as cache_dir:
        os.environ["TRITON_CACHE_DIR"] = cache_dir  # what the spawned workers inherit
        try:
            context = multiprocessing.get_context("spawn")  # no forked triton / torch state
            with ProcessPoolExecutor(workers, mp_context=context) as pool:
                return list(pool.map(compile_job, job_list))
        finally:
            if saved is None:
                del os.environ["TRITON_CACHE_DIR"]
            else:
                os.environ["TRITON_CACHE_DIR"] = saved


COLUMNS = ("variants", "kernel", "target", "config", "registers", "spilled_B", "shared_B",
           "estimate_B", "limit_B", "fits")


def table_lines(fits: Sequence[Fit]) -> list[str]:
    """One row a compilation: variant, kernel, config, registers, spills, shared memory, fits."""
    rows = [COLUMNS]
    for fit in fits:
        job = fit.job
        rows.append(("/".join(job.variants), job.kernel, job.target.name, job.config,
                     str(fit.registers), str(fit.spilled_bytes), str(fit.shared),
                     str(job.estimate), str(job.target.max_shared),
                     "yes" if fit.fits else f"NO{': ' + fit.error if fit.error else ''}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(COLUMNS) - 1)]
    return ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)) + "  " + row[-1]
            for row in rows]
