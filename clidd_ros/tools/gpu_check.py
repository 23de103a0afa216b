"""`python -m clidd_ros.tools.gpu_check`: the fused kernels on a GPU, within a time budget.

    python -m clidd_ros.tools.gpu_check [--out DIR] [--budget-s 270] [--smoke]

The steps, what each checks and the exit codes: :mod:`clidd_ros.benchmarks.gpu_check`.
Exit 3: no CUDA device (nothing run).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from ..benchmarks.gpu_check import DEFAULT_BUDGET_S, Run, check

    parser = argparse.ArgumentParser(prog="gpu_check", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.environ.get("OUT", "bench_output/gpu_check"))
    parser.add_argument("--budget-s", type=float, default=None,
                        help=f"seconds before the steps left are skipped (default "
                             f"{DEFAULT_BUDGET_S:.0f}; none with --smoke)")
    parser.add_argument("--smoke", action="store_true",
                        help="CPU, TRITON_INTERPRET=1, small inputs (CI)")
    args = parser.parse_args(argv)
    # triton reads TRITON_INTERPRET when it decorates the kernels: set before importing them.
    if args.smoke:
        os.environ["TRITON_INTERPRET"] = "1"
    else:
        os.environ.pop("TRITON_INTERPRET", None)
    import torch
    if not args.smoke and not torch.cuda.is_available():
        print("gpu_check: no CUDA device (torch.cuda.is_available() is False); nothing run",
              file=sys.stderr)
        return 3
    budget_s = args.budget_s or (float("inf") if args.smoke else DEFAULT_BUDGET_S)
    return check(Run(Path(args.out), budget_s, args.smoke), torch)


if __name__ == "__main__":
    sys.exit(main())
