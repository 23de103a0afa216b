"""`clidd-bench`: one CLI, one subcommand per benchmark module.

Each benchmark lives in its own module of :mod:`clidd_ros.benchmarks` exposing
``add_arguments(parser)`` and ``run(args) -> int``; a module is imported only when its
subcommand is parsed, so ``clidd-bench --help`` stays fast (the benchmarks import torch).
A benchmark's ValueError, FileNotFoundError or RuntimeError is printed as one line (exit 2).
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "extract": "per-variant extraction latency split by stage, FLOPs, and baselines",
    "sizes": "FPS against camera resolution and max_image_size, CLIDD beside ORB",
    "kernel": "fused vs unfused description kernel over keypoint counts",
    "match": "match() beside extraction, and the matcher node's latency over a bag",
    "accuracy": "MHA / matching precision on synthetic homographies or HPatches",
    "node": "node overhead and drop rate over real DDS",
    "soak": "long run at 30 Hz: latency and RSS over time",
    "adapters": "msg_adapters packing / image conversion cost",
    "transport": "camera images delivered over DDS, by size and Fast DDS settings",
    "fleet": "clidd-bag process over many bags: one local process vs Ray workers",
    "all": "the CPU suite of `make bench`: accuracy + extract, refreshes docs/benchmarks.md",
}


MODULES = {"all": "suite"}  # the subcommands whose module is not named after them


def _module(name: str):
    return importlib.import_module(f"clidd_ros.benchmarks.{MODULES.get(name, name)}")


class _BenchmarkParser(argparse.ArgumentParser):
    """A subcommand's parser: its benchmark module adds its arguments when this subcommand is
    parsed (its --help included), not when the CLI is built."""

    def __init__(self, *args, benchmark: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self._benchmark = benchmark

    def parse_known_args(self, args=None, namespace=None):
        if self._benchmark is not None:
            name, self._benchmark = self._benchmark, None
            _module(name).add_arguments(self)
        return super().parse_known_args(args, namespace)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                parser_class=_BenchmarkParser)
    for name, help_text in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text, benchmark=name)
        sp.add_argument("--out", default=None, help="folder for CSV / markdown / plots")
    return parser


def main(argv: list[str] | None = None) -> int:
    from ..runtime import configure_fastdds, configure_openmp

    configure_openmp()  # before the benchmark modules import torch
    configure_fastdds()  # before a benchmark's rclpy.init (its images are large)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from ..runtime import shorten_gil_switch_interval, tune_allocator

    tune_allocator()  # as the nodes do, so that timings match what they run (machine lines)
    shorten_gil_switch_interval()
    try:
        return int(_module(args.command).run(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"clidd-bench {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
