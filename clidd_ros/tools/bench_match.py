"""`clidd-bench match`: dual-softmax (row-block chunked) vs MNN matching, time and memory.

For N keypoints per image (N0 = N1 = N, default 1024 ... 16384 in log2 steps) and descriptor
width D, image 1's descriptors are a noisy permutation of image 0's, so both matchers find
matches. Implementations: ``dual_softmax`` (clidd_ros.matching.match, default row block),
``dual_softmax_full`` (the same with one block of all N rows: the whole N x N matrix at once)
and ``mnn``. Latency is the median of ``--repeat`` calls after a warm-up; peak memory is
measured as in ``clidd-bench kernel`` (torch.profiler allocation events on the CPU,
max_memory_allocated on CUDA). Writes match.csv and match.png into --out
(default bench_output/match).
"""
from __future__ import annotations

import argparse
import csv
from functools import partial
from pathlib import Path

import torch

from ..matching import match
from .bench_kernel import latency_s, peak_bytes

DEFAULT_OUT = Path("bench_output/match")
FIELDS = ("method", "device", "n", "dim", "latency_ms", "peak_mib", "matches")
METHODS = ("dual_softmax", "dual_softmax_full", "mnn")


def make_descriptors(count: int, dim: int, device: torch.device, noise: float = 0.1,
                     seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    d0 = torch.nn.functional.normalize(torch.randn(count, dim, generator=gen), dim=1)
    d1 = d0[torch.randperm(count, generator=gen)] + noise * torch.randn(count, dim,
                                                                         generator=gen)
    d1 = torch.nn.functional.normalize(d1, dim=1)
    return d0.to(device), d1.to(device)


def matcher(method: str, d0: torch.Tensor, d1: torch.Tensor):
    if method == "dual_softmax_full":
        return partial(match, d0, d1, method="dual_softmax", block=max(1, d0.shape[0]))
    return partial(match, d0, d1, method=method)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", nargs="+", type=int, default=[1024, 2048, 4096, 8192, 16384],
                        help="keypoints per image (default: 1024 ... 16384 in log2 steps)")
    parser.add_argument("--dim", type=int, nargs="+", default=[64, 128],
                        help="descriptor widths (default: 64 128)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeat", type=int, default=5, help="timed calls per point")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for method, dim in dict.fromkeys((r["method"], r["dim"]) for r in rows):
        sel = [r for r in rows if r["method"] == method and r["dim"] == dim]
        ns = [r["n"] for r in sel]
        axes[0].plot(ns, [r["latency_ms"] for r in sel], marker="o", label=f"{method} D={dim}")
        axes[1].plot(ns, [max(r["peak_mib"], 1e-3) for r in sel], marker="o",
                     label=f"{method} D={dim}")
    for ax, label in zip(axes, ("latency (ms)", "peak memory (MiB)"), strict=True):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log", base=2)
        ax.set_xlabel("keypoints per image N")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.suptitle(f"descriptor matching on {rows[0]['device']}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    device = torch.device(args.device)
    out = Path(args.out) if args.out else DEFAULT_OUT
    out.mkdir(parents=True, exist_ok=True)
    label = torch.cuda.get_device_name(device) if device.type == "cuda" else \
        f"cpu ({torch.get_num_threads()} threads)"
    rows = []
    for dim in args.dim:
        for count in args.n:
            d0, d1 = make_descriptors(count, dim, device)
            for method in args.methods:
                call = matcher(method, d0, d1)
                seconds = latency_s(call, device, args.repeat)
                row = {"method": method, "device": label, "n": count, "dim": dim,
                       "latency_ms": round(seconds * 1e3, 3),
                       "peak_mib": round(peak_bytes(call, device) / 2**20, 3),
                       "matches": len(call()[0])}
                rows.append(row)
                print(",".join(str(row[f]) for f in FIELDS), flush=True)
    with open(out / "match.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, out / "match.png")
    print(f"wrote {out / 'match.csv'} and {out / 'match.png'}")
    return 0
