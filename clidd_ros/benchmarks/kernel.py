"""`clidd-bench kernel`: the description head, fused/chunked vs unfused, over keypoint counts.

For every variant and N = 1024 ... 16384 (log2 steps) it measures latency
(:func:`.measure.median_ms` of ``--repeat`` timed calls after a warm-up), keypoints/s and peak
memory (:func:`.measure.peak_bytes`), writes
``kernel.csv`` and ``kernel.png`` (log2 axes, like the paper's kernel-fusion figure) into
``--out`` (default bench_output/kernel).

``--aot`` measures nothing: it compiles the fused kernels ahead of time for sm_90 and sm_87
on the CPU (:mod:`clidd_ros.kernels.triton_aot`), prints variant, kernel, target, config,
registers, spilled bytes, shared memory and whether it fits, and exits 1 when a config the
autotuner keeps does not fit or spills.

Implementations: ``unfused`` (describe_unfused: every level's samples for all N keypoints in
one tensor, then one matmul), ``chunked`` (describe_torch, the CPU path) and, on CUDA,
``fused`` (the Triton kernels).
"""
from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import torch

from ..backends import interpreter_mode
from ..kernels import HeadWeights, describe_torch, describe_unfused
from ..model.config import VARIANTS, get_config
from .measure import median_ms, peak_bytes, pyplot, save_figure

DEFAULT_OUT = Path("bench_output/kernel")
FIELDS = ("variant", "impl", "device", "n", "latency_ms", "keypoints_per_s", "peak_mib")


def make_inputs(variant: str, count: int, image_size: tuple[int, int], device: torch.device,
                dtype: torch.dtype = torch.float32, seed: int = 0, batch: int = 1,
                border: bool = False):
    """Random feature maps (1/2, 1/8, 1/32 of the image), keypoints and head weights;
    ``border``: the first keypoints of every image on its corners and edges, and just off it."""
    cfg = get_config(variant)
    height, width = image_size
    gen = torch.Generator().manual_seed(seed)
    features = [torch.randn(batch, c, height // s, width // s, generator=gen).to(device, dtype)
                for c, s in zip(cfg.channels, (2, 8, 32), strict=True)]
    keypoints = torch.rand(batch, count, 2, generator=gen) * torch.tensor([width - 1.0,
                                                                          height - 1.0])
    if border:
        edges = torch.tensor([[0.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0],
                              [width - 1.0, 0.0], [-0.5, height / 3], [width - 0.5, 3.25],
                              [-3.0, -3.0], [width + 2.0, height / 2]])[:count]
        keypoints[:, :len(edges)] = edges
    keypoints = keypoints.to(device)
    rows = cfg.offset_sets * cfg.m * 2
    pred_w = (torch.randn(rows, cfg.predictor_in, generator=gen) * 0.1).to(device)
    pred_b = torch.randn(rows, generator=gen).to(device)
    agg_w = (torch.randn(cfg.c_desc, cfg.c_sum, cfg.m, generator=gen)
             / (cfg.c_sum * cfg.m) ** 0.5).to(device)
    agg_b = torch.zeros(cfg.c_desc).to(device)
    return (features, keypoints, image_size, HeadWeights(pred_w, pred_b, agg_w, agg_b)), \
        cfg.max_offset


def implementations(device: torch.device) -> dict[str, Callable]:
    impls = {"unfused": describe_unfused, "chunked": describe_torch}
    if device.type == "cuda":
        from ..kernels.triton_ops import describe_triton
        impls["fused"] = describe_triton
    return impls


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), metavar="NAME",
                        help="variants to measure (default: all nine)")
    parser.add_argument("--n", nargs="+", type=int, default=[1024, 2048, 4096, 8192, 16384],
                        help="keypoint counts (default: 1024 ... 16384 in log2 steps)")
    parser.add_argument("--impl", nargs="+", default=None,
                        help="implementations (default: unfused, chunked and, on CUDA, fused)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", choices=("float32", "float16"), default="float32",
                        help="feature-map dtype (float16 only for the fused kernel)")
    parser.add_argument("--image-size", type=int, nargs=2, default=(480, 640),
                        metavar=("H", "W"))
    parser.add_argument("--repeat", type=int, default=5, help="timed calls per point")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--aot", action="store_true",
                        help="compile every autotune config for sm_90 and sm_87 on the CPU "
                             "and check registers, spills and shared memory (no timing)")
    parser.add_argument("--targets", nargs="+", default=None, metavar="SM",
                        help="--aot targets (default: sm_90 sm_87)")
    parser.add_argument("--jobs", type=int, default=None,
                        help="--aot compiler processes (default: one per CPU)")


def plot(rows: list[dict], path: Path) -> None:
    fig, axes = pyplot().subplots(1, 2, figsize=(12, 4.5))
    for (variant, impl) in dict.fromkeys((r["variant"], r["impl"]) for r in rows):
        sel = [r for r in rows if r["variant"] == variant and r["impl"] == impl]
        style = {"unfused": "--", "chunked": "-", "fused": "-"}.get(impl, ":")
        ns = [r["n"] for r in sel]
        axes[0].plot(ns, [r["keypoints_per_s"] for r in sel], style, marker="o",
                     label=f"{variant} {impl}")
        axes[1].plot(ns, [max(r["peak_mib"], 1e-3) for r in sel], style, marker="o",
                     label=f"{variant} {impl}")
    for ax, label in zip(axes, ("keypoints / s", "peak memory (MiB)"), strict=True):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log", base=2)
        ax.set_xlabel("keypoints N")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].legend(fontsize=6, ncol=2)
    fig.suptitle(f"CLIDD description head on {rows[0]['device']}")
    save_figure(fig, path)


def run_aot(args: argparse.Namespace) -> int:
    """The ahead-of-time fit check: table on stdout, exit 1 when a kept config fails."""
    if interpreter_mode():
        raise ValueError("--aot compiles the kernels: unset TRITON_INTERPRET")
    import triton

    from ..kernels import triton_aot
    targets = [t for t in triton_aot.TARGETS if args.targets is None or t.name in args.targets]
    unknown = set(args.targets or ()) - {t.name for t in targets}
    if unknown:
        raise ValueError(f"unknown --targets {sorted(unknown)}; choose from "
                         f"{list(triton_aot.TARGET_NAMES)}")
    started = time.perf_counter()
    jobs = triton_aot.jobs(args.variants, targets, getattr(torch, args.dtype))
    fits = triton_aot.check(jobs, args.jobs)
    for line in triton_aot.table_lines(fits):
        print(line)
    failed = [fit for fit in fits if not fit.fits]
    print(f"triton {triton.__version__}, {args.dtype} maps: {len(fits)} compilations in "
          f"{time.perf_counter() - started:.0f} s; "
          + (f"{len(failed)} kept configs do not fit" if failed else "every kept config fits"))
    return 1 if failed else 0


def run(args: argparse.Namespace) -> int:
    if args.aot:
        return run_aot(args)
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    available = implementations(device)
    impls = args.impl or list(available)
    unknown = [name for name in impls if name not in available]
    if unknown:
        raise ValueError(f"{unknown} unavailable on {device}; choose from {list(available)}")
    if dtype == torch.float16 and impls != ["fused"]:
        raise ValueError("--dtype float16 needs --impl fused")
    out = Path(args.out) if args.out else DEFAULT_OUT
    out.mkdir(parents=True, exist_ok=True)
    label = torch.cuda.get_device_name(device) if device.type == "cuda" else \
        f"cpu ({torch.get_num_threads()} threads)"
    rows = []
    with open(out / "kernel.csv", "w", newline="") as handle:  # row by row: partial runs count
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        writer.writeheader()
        for variant in args.variants:
            for count in args.n:
                inputs, max_offset = make_inputs(variant, count, tuple(args.image_size),
                                                 device, dtype)
                for impl in impls:
                    call = partial(available[impl], *inputs, max_offset=max_offset)
                    with torch.no_grad():
                        seconds = median_ms(call, device, args.repeat) / 1e3
                        peak = peak_bytes(call, device)
                    row = {"variant": get_config(variant).name, "impl": impl, "device": label,
                           "n": count, "latency_ms": round(seconds * 1e3, 3),
                           "keypoints_per_s": round(count / seconds, 1),
                           "peak_mib": round(peak / 2**20, 3)}
                    rows.append(row)
                    writer.writerow(row)
                    handle.flush()
                    print(",".join(str(row[f]) for f in FIELDS), flush=True)
    plot(rows, out / "kernel.png")
    print(f"wrote {out / 'kernel.csv'} and {out / 'kernel.png'}")
    return 0
