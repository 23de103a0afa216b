"""`clidd-bench`: one CLI, one subcommand per benchmark module.

Each benchmark lives in its own module ``clidd_ros.tools.bench_<name>`` exposing
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when their
subcommand runs, so ``--help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "extract": "per-variant extraction latency split by stage, FLOPs, and baselines",
    "kernel": "fused vs unfused description kernel over keypoint counts",
    "match": "dual-softmax (chunked) vs MNN time and memory",
    "accuracy": "MHA / matching precision on synthetic homographies or HPatches",
    "node": "node overhead and drop rate over real DDS",
    "soak": "long run at 30 Hz: latency and RSS over time",
    "adapters": "msg_adapters packing / image conversion cost",
    "all": "the CPU suite of `make bench`: accuracy + extract, refreshes docs/benchmarks.md",
}


def _module(name: str):
    return importlib.import_module(f"clidd_ros.tools.bench_{name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        sp.add_argument("--out", default=None, help="folder for CSV / markdown / plots")
        try:
            _module(name).add_arguments(sp)
        except ModuleNotFoundError as exc:
            if exc.name != f"clidd_ros.tools.bench_{name}":
                raise
            sp.set_defaults(unavailable=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ..runtime import configure_openmp

    configure_openmp()  # before the benchmark modules import torch
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if getattr(args, "unavailable", False):
        print(f"clidd-bench {args.command}: not implemented yet", file=sys.stderr)
        return 2
    from ..runtime import shorten_gil_switch_interval, tune_allocator

    tune_allocator()  # as the nodes do, so that timings match what they run (machine lines)
    shorten_gil_switch_interval()
    return int(_module(args.command).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
