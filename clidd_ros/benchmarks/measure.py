"""What every benchmark shares: how it measures, what it parses, how it reports.

Measuring: :func:`median_ms` (a warm-up, then the median of timed calls: CUDA events on a
GPU, the wall clock on the CPU) and :func:`peak_bytes` (the high-water mark of the bytes
torch allocates during one call); the deadline-bounded loops of :mod:`clidd_ros.timing` for
the rows that must fit a time budget. Parsing: comma-separated lists of integers, variants,
baselines and camera sizes (W x H), with one-line errors naming the bad item. Reporting: the
run header (command and machine, from :mod:`clidd_ros.report`, which also has the markdown
tables and CSV files), report files and plots.

Imports only the standard library at import time (``gpu_check`` runs where torch and triton
are all there is); torch, OpenCV and matplotlib are imported by the functions that use them.
"""
from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from ..report import command_line, machine_lines

RUNTIME_SIZE = (480, 640)  # (H, W): the paper's runtime protocol
ALIKED_MODELS = ("aliked-t16", "aliked-n16", "aliked-n32")
OPENCV_BASELINES = ("ORB", "SIFT")


# ------------------------------------------------------------------------------ measuring

def median_ms(call: Callable[[], object], device, repeat: int) -> float:
    """Median time (ms) of ``repeat`` calls after one untimed warm-up (tuning, compiling):
    CUDA events on a GPU, the wall clock on the CPU."""
    import torch

    call()
    times = []
    for _ in range(repeat):
        if device.type == "cuda":
            start, end = (torch.cuda.Event(enable_timing=True),
                          torch.cuda.Event(enable_timing=True))
            start.record()
            call()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
        else:
            started = time.perf_counter()
            call()
            times.append((time.perf_counter() - started) * 1e3)
    return statistics.median(times)


def peak_bytes(call: Callable[[], object], device) -> int:
    """Peak bytes allocated while ``call()`` runs, above the allocation before the call.

    On CUDA torch.cuda.max_memory_allocated(); on the CPU replayed from the allocation and
    free events torch.profiler records with ``profile_memory=True`` (inputs excluded)."""
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        call()
        torch.cuda.synchronize(device)
        return torch.cuda.max_memory_allocated(device) - before
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        call()
    events = sorted((e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"
                     and e.device_type() == torch.autograd.DeviceType.CPU),
                    key=lambda e: e.start_ns())
    current = peak = 0
    for event in events:
        current += event.nbytes()
        peak = max(peak, current)
    return peak


# ------------------------------------------------------------------------------ parsing

def names(spec: str | None) -> list[str]:
    """'a, b,,c' -> ['a', 'b', 'c']; None or '' -> []."""
    return [s.strip() for s in (spec or "").split(",") if s.strip()]


def parse_int_list(spec: str) -> list[int]:
    try:
        values = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError as exc:
        raise ValueError(f"expected comma-separated integers, got {spec!r}") from exc
    if not values or min(values) < 1:
        raise ValueError(f"expected positive integers, got {spec!r}")
    return values


def variant_list(spec: str | None) -> list[str]:
    """'all' -> every variant; 'a48,n64' -> ['A48', 'N64']; an unknown name is an error."""
    from ..model.config import VARIANTS

    chosen = list(VARIANTS) if spec == "all" else [v.upper() for v in names(spec)]
    unknown = [v for v in chosen if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown}; choose among {', '.join(VARIANTS)}")
    return chosen


BASELINES = (*OPENCV_BASELINES, *ALIKED_MODELS)


def add_baselines_argument(parser) -> None:
    """``--baselines``, every one by default (accuracy and extract compare the same ones)."""
    parser.add_argument("--baselines", default=",".join(BASELINES),
                        help=f"comma-separated baselines among {', '.join(BASELINES)} "
                             "('' for none)")


def unknown_baseline(name: str) -> ValueError:
    return ValueError(f"unknown baseline {name!r}; choose among {', '.join(BASELINES)}")


def parse_sizes(spec: str) -> list[tuple[int, int]]:
    """'640x480,1280x720' -> [(480, 640), (720, 1280)] as (H, W)."""
    sizes = []
    for item in names(spec):
        width, _, height = item.lower().partition("x")
        if not (width.isdigit() and height.isdigit()) or min(int(width), int(height)) < 32:
            raise ValueError(f"a size is WxH with both sides >= 32, got {item!r}")
        sizes.append((int(height), int(width)))
    if not sizes:
        raise ValueError(f"no sizes in {spec!r}")
    return sizes


# ------------------------------------------------------------------------------ reporting

def load_average() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def run_header() -> list[str]:
    """The command and the machine, printed now (before the load the run adds) and returned
    for the report."""
    header = [f"command: `{command_line()}`", *machine_lines()]
    print("\n".join(header), flush=True)
    return header


def start_run(args, default_out: Path) -> tuple[Path, list[str]]:
    """The output folder (``--out`` or ``default_out``, created) and the run header, after
    applying ``--threads`` where the benchmark has it (the header records the count)."""
    import torch

    out = Path(args.out or default_out)
    out.mkdir(parents=True, exist_ok=True)
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    return out, run_header()


def row_printer(line: str) -> Callable[[dict], None]:
    """A progress callback printing each row as it is measured: ``line.format(**row)``."""
    return lambda row: print(line.format(**row), flush=True)


def bullets(lines: Sequence[str]) -> list[str]:
    return [f"- {line}" for line in lines]


def write_report(path: Path, title: str, header: Sequence[str], body: Sequence[str]) -> None:
    """``# title``, the header as bullets, then ``body`` (lines), into ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join([f"# {title}", "", *bullets(header), "", *body]) + "\n")


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)


def line_plot(lines: dict[str, list[tuple[float, float]]], path: Path, *, xlabel: str,
              ylabel: str, title: str, base: int = 10) -> None:
    """One line per label on log axes (``base``); CLIDD rows solid, baselines dashed."""
    fig, ax = pyplot().subplots(figsize=(8, 5.5))
    for label, points in lines.items():
        ax.plot(*zip(*sorted(points), strict=True),
                "-o" if label.startswith("CLIDD") else "--s", label=label, markersize=4)
    ax.set_xscale("log", base=base)
    ax.set_yscale("log", base=base)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2 if len(lines) > 8 else 1)
    save_figure(fig, path)
