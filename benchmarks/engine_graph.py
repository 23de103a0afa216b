#!/usr/bin/env python3
"""Per-frame work around an engine's network: outside the graph or inside it.

    .venv/bin/python benchmarks/engine_graph.py [--variants A48,M64] [--calls 100]

For each installed engine and variant, at 640x480 (the first validation photo of ../shared on
which ORB finds its 1024 keypoints, as `clidd-bench extract` picks them; else a synthetic
texture), 1024 keypoints, shipped weights, one thread. The candidates are called one after the
other, ``--calls`` times after a warm-up, the order reversed every other time, and a figure is
the median of its calls: candidates are timed milliseconds apart, so a change of load (the
figures in docs/bench/engine_graph.md were measured beside other jobs) hits all of them alike.
Prints the markdown tables of that page.

Each move times the same work with the stage outside the graph and inside it:

- uint8 RGB -> float32 NCHW in [0, 1]: ``image_to_tensor`` + the plain dense graph, or the
  graph with a uint8 input (cast, / 255, transpose before the first convolution);
- the same for a uint8 gray image and the gray graph;
- NMS + border + top-k: the plain graph + ``select_keypoints``, or the graph with the
  selection (``Selection(1024, 2)``) + ``keypoints_from_top_k``;
- NMS alone, as a bool mask output: torch's ``nms_mask`` on the logits against what the
  mask graph costs over the plain one (the rest of the selection being the same either way);
- not a move, but the shape that decides them: the plain graph and the one with the selection
  with a dynamic batch axis against a batch fixed at 1 (the "outside" column is the dynamic).

Besides, each stage alone, and the whole frame, before (the three-pass conversion that
``image_to_tensor`` did: float copy, division, transposed copy; the plain graph with its
dynamic batch axis; ``select_keypoints``; description) and after
(``Extractor(backend=engine)``, with what won), image -> numpy features.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from clidd_ros.runtime import configure_openmp, shorten_gil_switch_interval, tune_allocator

configure_openmp()  # before torch is imported, and the process settings below: as clidd-bench
tune_allocator()
shorten_gil_switch_interval()

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

from clidd_ros.backends import installed_engines  # noqa: E402
from clidd_ros.benchmarks.extract import benchmark_images  # noqa: E402
from clidd_ros.engines.export import (  # noqa: E402
    DENSE_GRAPHS,
    DenseGraph,
    Selection,
    separable_window_max,
    trace_to_onnx,
)
from clidd_ros.engines.runners import open_runner  # noqa: E402
from clidd_ros.extractor import Extractor, image_to_tensor  # noqa: E402
from clidd_ros.model.postprocess import (  # noqa: E402
    keypoints_from_top_k,
    nms_mask,
    select_keypoints,
)
from clidd_ros.report import machine_lines, markdown_table  # noqa: E402

SIZE = (480, 640)
KEYPOINTS = 1024
NMS_RADIUS = 2
STAGES = ("preprocess", "backbone", "detect", "postprocess", "describe")


class NmsMaskGraph(nn.Module):
    """The plain dense graph + NMS as a bool mask output (the move that lost in OpenVINO)."""

    def __init__(self, model):
        super().__init__()
        self.dense = DenseGraph(model, SIZE)

    def forward(self, image: torch.Tensor):
        logits, *levels = self.dense(image)
        return (logits, *levels, logits == separable_window_max(logits, NMS_RADIUS))


def three_pass_conversion(image: np.ndarray) -> torch.Tensor:
    """image_to_tensor before: a float32 copy, a division, a transposed copy."""
    tensor = torch.from_numpy(np.array(image, dtype=np.float32))
    tensor /= 255.0
    return tensor.permute(2, 0, 1)[None].contiguous()


def candidate_graphs(model, engine: str, folder: Path) -> dict:
    """Each candidate dense graph, traced into ``folder`` and opened in ``engine``."""
    image = torch.rand(1, 3, *SIZE, generator=torch.Generator().manual_seed(0))
    rgb8 = (image * 255).to(torch.uint8)
    candidates = {
        "plain": (DenseGraph(model, SIZE), image),
        "gray": (DenseGraph(model, SIZE, channels=1), image[:, :1]),
        "rgb8": (DenseGraph(model, SIZE, uint8=True), rgb8.permute(0, 2, 3, 1).contiguous()),
        "gray8": (DenseGraph(model, SIZE, channels=1, uint8=True), rgb8[:, 0]),
        "selection": (DenseGraph(model, SIZE, selection=Selection(KEYPOINTS, NMS_RADIUS)),
                      image),
        "nms_mask": (NmsMaskGraph(model), image),
    }
    graphs = {}
    with torch.no_grad():
        for name, (module, example) in [*candidates.items(),
                                        *[(f"{name}_dynamic_batch", candidates[name])
                                          for name in ("plain", "selection")]]:
            path = folder / f"{name}.onnx"
            outputs = [f"output{i}" for i in range(len(module.eval()(example)))]
            dynamic = ({axis: {0: "batch"} for axis in ["image", *outputs]}
                       if name.endswith("_dynamic_batch") else None)
            trace_to_onnx(module, (example,), path, ["image"], outputs, dynamic)
            # The runner picks its part by the input (dtype, channels): one file for all.
            graphs[name] = open_runner(engine, dict.fromkeys(DENSE_GRAPHS, path), 1).dense
    return graphs


@torch.inference_mode()  # as the Extractor runs
def measure(engine: str, variant: str, rgb: np.ndarray, folder: Path,
            calls: int) -> dict[str, float]:
    extractor = Extractor(variant, backend=engine, max_keypoints=KEYPOINTS,
                          nms_radius=NMS_RADIUS)
    graphs = candidate_graphs(extractor.model, engine, folder)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    image = image_to_tensor(rgb).numpy()
    logits, *levels = (torch.from_numpy(out) for out in graphs["plain"](image))
    (keypoints, _), = select_keypoints(logits, KEYPOINTS, NMS_RADIUS)

    def selection_outside():
        frame_logits = torch.from_numpy(graphs["plain"](image)[0])
        return select_keypoints(frame_logits, KEYPOINTS, NMS_RADIUS)

    def selection_inside():
        frame_logits, *_, scores, indices = (torch.from_numpy(out)
                                             for out in graphs["selection"](image))
        return keypoints_from_top_k(frame_logits, scores, indices, NMS_RADIUS)

    def before():
        tensor = three_pass_conversion(rgb)
        frame_logits, *frame_levels = (torch.from_numpy(out) for out in
                                       graphs["plain_dynamic_batch"](tensor.numpy()))
        (points, scores), = select_keypoints(frame_logits, KEYPOINTS, NMS_RADIUS)
        descriptors = extractor._describe(frame_levels, points[None], SIZE)
        return points.numpy(), scores.numpy(), descriptors.numpy()

    after_stages = []
    candidates = {
        # stages alone
        "conversion_3pass": lambda: three_pass_conversion(rgb),
        "conversion_1pass": lambda: image_to_tensor(rgb),
        "graph_plain": lambda: graphs["plain"](image),
        "graph_plain_dynamic_batch": lambda: graphs["plain_dynamic_batch"](image),
        "graph_selection": lambda: graphs["selection"](image),
        "graph_selection_dynamic_batch": lambda: graphs["selection_dynamic_batch"](image),
        "graph_nms_mask": lambda: graphs["nms_mask"](image),
        "nms_torch": lambda: nms_mask(logits, NMS_RADIUS),
        "selection_torch": lambda: select_keypoints(logits, KEYPOINTS, NMS_RADIUS),
        "describe": lambda: extractor._describe(levels, keypoints[None], SIZE),
        # the same work with a stage outside or inside the graph
        "rgb_float": lambda: graphs["plain"](image_to_tensor(rgb).numpy()),
        "rgb_uint8": lambda: graphs["rgb8"](rgb[None]),
        "gray_float": lambda: graphs["gray"](image_to_tensor(gray, gray_channels=1).numpy()),
        "gray_uint8": lambda: graphs["gray8"](gray[None]),
        "selection_outside": selection_outside,
        "selection_inside": selection_inside,
        "frame_before": before,
        "frame_after": lambda: after_stages.append(extractor(rgb).timings_ms),
    }
    for call in candidates.values():  # warm-up
        call()
    after_stages.clear()
    latencies: dict[str, list[float]] = {name: [] for name in candidates}
    for index in range(calls):
        for name in list(candidates) if index % 2 == 0 else list(candidates)[::-1]:
            start = time.perf_counter()
            candidates[name]()
            latencies[name].append((time.perf_counter() - start) * 1e3)
    result = {name: statistics.median(values) for name, values in latencies.items()}
    for stage in STAGES:
        result[f"after_{stage}"] = statistics.median(t[stage] for t in after_stages)
    return result


def move_rows(engine: str, variant: str, m: dict[str, float]) -> list[dict]:
    moves = (("uint8 RGB conversion", "conversion + graph", m["rgb_float"], m["rgb_uint8"]),
             ("uint8 gray conversion", "conversion + gray graph", m["gray_float"],
              m["gray_uint8"]),
             ("NMS + border + top-k", "graph + keypoint selection", m["selection_outside"],
              m["selection_inside"]),
             ("NMS alone (mask output)", "NMS; mask graph - plain graph", m["nms_torch"],
              m["graph_nms_mask"] - m["graph_plain"]),
             ("batch of 1 fixed", "plain graph, batch dynamic / 1", m["graph_plain_dynamic_batch"],
              m["graph_plain"]),
             ("batch of 1 fixed", "graph with selection, dynamic / 1",
              m["graph_selection_dynamic_batch"], m["graph_selection"]))
    return [{"engine": engine, "variant": variant, "move": move, "work": work,
             "outside": outside, "inside": inside, "gain": outside - inside}
            for move, work, outside, inside in moves]


def frame_rows(engine: str, variant: str, m: dict[str, float]) -> list[dict]:
    before = {"path": "before", "preprocess": m["conversion_3pass"],
              "backbone": m["graph_plain_dynamic_batch"], "detect": 0.0,
              "postprocess": m["selection_torch"],
              "describe": m["describe"], "total": m["frame_before"]}
    after = {"path": "after", **{stage: m[f"after_{stage}"] for stage in STAGES},
             "total": m["frame_after"]}
    return [{"engine": engine, "variant": variant, **row, "fps": 1e3 / row["total"]}
            for row in (before, after)]


MOVE_COLUMNS = (("engine", "engine", ""), ("variant", "variant", ""),
                ("into the graph", "move", ""), ("work timed", "work", ""),
                ("outside ms", "outside", ".2f"), ("inside ms", "inside", ".2f"),
                ("gain ms", "gain", "+.2f"))
FRAME_COLUMNS = (("engine", "engine", ""), ("variant", "variant", ""), ("path", "path", ""),
                 *[(f"{stage} ms", stage, ".2f") for stage in (*STAGES, "total")],
                 ("FPS", "fps", ".1f"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="A48,M64")
    parser.add_argument("--calls", type=int, default=100, help="timed calls per candidate")
    args = parser.parse_args(argv)
    engines = installed_engines()
    if not engines:
        print("engine_graph.py: no engine installed (pip install .[engines])", file=sys.stderr)
        return 2
    if args.calls < 1:
        print("engine_graph.py: --calls must be >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    bench = benchmark_images(None, KEYPOINTS, SIZE)
    print("\n".join(f"- {line}" for line in
                    [f"`{' '.join(sys.argv)}`", *machine_lines(), f"image: {bench.source}"]))
    moves, frames = [], []
    with tempfile.TemporaryDirectory() as folder:
        os.environ["CLIDD_ENGINE_CACHE"] = folder  # the extractors' graphs, exported here
        for variant in args.variants.split(","):
            for engine in engines:
                graphs = Path(folder) / f"{engine}_{variant}"
                graphs.mkdir()
                result = measure(engine, variant, bench.images[0], graphs, args.calls)
                moves += move_rows(engine, variant, result)
                frames += frame_rows(engine, variant, result)
                print(f"measured {engine} {variant}", file=sys.stderr, flush=True)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"- load average (1/5/15 min) at the end: {load}\n")
    print(markdown_table(moves, MOVE_COLUMNS) + "\n")
    print(markdown_table(frames, FRAME_COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
