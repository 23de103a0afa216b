#!/usr/bin/env python3
"""One dense graph for every image size (dynamic H, W) or one per size.

    .venv/bin/python benchmarks/dynamic_size.py [--variants A48,M64] [--rounds 150]

The engine cache exports a fixed-size dense graph per network size. The alternative is one
graph with dynamic H and W. For each installed engine and variant (shipped weights, one
thread), both graphs are traced from the same network, opened, checked to give the same
outputs at 640x480, and called in turn at 640x480 for ``--rounds`` rounds (order reversed
every other round, so load from other jobs hits both alike); also the dynamic graph at a
second size, 1280x704, against a fixed graph of that size. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from clidd_ros.runtime import configure_openmp

configure_openmp()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from clidd_ros.backends import installed_engines  # noqa: E402
from clidd_ros.engines.export import DENSE_GRAPHS, DenseGraph, trace_to_onnx  # noqa: E402
from clidd_ros.engines.runners import open_runner  # noqa: E402
from clidd_ros.extractor import Extractor  # noqa: E402
from clidd_ros.render import procedural_texture  # noqa: E402
from clidd_ros.report import machine_lines, markdown_table  # noqa: E402
from clidd_ros.timing import time_in_turn  # noqa: E402

SIZES = ((480, 640), (704, 1280))


def graph(model, size: tuple[int, int], path: Path, engine: str, dynamic: bool):
    module = DenseGraph(model, size).eval()
    example = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        outputs = [f"output{i}" for i in range(len(module(example)))]
        axes = ({name: {2: f"{name}_h", 3: f"{name}_w"} for name in ["image", *outputs]}
                if dynamic else None)
        trace_to_onnx(module, (example,), path, ["image"], outputs, axes)
    return open_runner(engine, dict.fromkeys(DENSE_GRAPHS, path), 1).dense


def measure(engine: str, variant: str, folder: Path, rounds: int) -> list[dict]:
    model = Extractor(variant, device="cpu", backend="torch").model
    dynamic = graph(model, SIZES[0], folder / f"{engine}_{variant}_dyn.onnx", engine, True)
    rows = []
    for size in SIZES:
        fixed = graph(model, size, folder / f"{engine}_{variant}_{size[0]}.onnx", engine, False)
        image = procedural_texture(*size, seed=5).transpose(2, 0, 1)[None]
        image = np.ascontiguousarray(image, dtype=np.float32) / 255
        for got, want in zip(dynamic(image), fixed(image), strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
        times = time_in_turn({"fixed": lambda _, run=fixed, x=image: run(x),
                              "dynamic": lambda _, x=image: dynamic(x)}, rounds)
        fixed_ms, dynamic_ms = (statistics.median(times[n]) for n in ("fixed", "dynamic"))
        rows.append({"engine": engine, "variant": variant, "size": f"{size[1]}x{size[0]}",
                     "fixed": fixed_ms, "dynamic": dynamic_ms,
                     "ratio": dynamic_ms / fixed_ms})
    return rows


COLUMNS = (("engine", "engine", ""), ("variant", "variant", ""), ("size", "size", ""),
           ("fixed-size graph ms", "fixed", ".2f"), ("dynamic H, W graph ms", "dynamic", ".2f"),
           ("dynamic / fixed", "ratio", ".3f"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="A48,M64")
    parser.add_argument("--rounds", type=int, default=150)
    args = parser.parse_args(argv)
    engines = installed_engines()
    if not engines:
        print("dynamic_size.py: no engine installed (pip install .[engines])", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    print("\n".join(f"- {line}" for line in [f"`{' '.join(sys.argv)}`", *machine_lines()]))
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for variant in args.variants.split(","):
            for engine in engines:
                rows += measure(engine, variant, Path(folder), args.rounds)
                print(f"measured {engine} {variant}", file=sys.stderr, flush=True)
    print()
    print(markdown_table(rows, COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
