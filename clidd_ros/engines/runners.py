"""ONNX Runtime and OpenVINO sessions over the exported graphs (numpy in, numpy out).

Both run on the CPU in float32 (OpenVINO's precision hint is set to f32: on CPUs with bf16
support its default would round the network to bf16) with ``threads`` intra-op threads and
one stream / sequential execution, i.e. latency mode for one frame at a time. Each dense graph
(RGB, gray, uint8 RGB, uint8 gray) is opened on first use.

``describes``: whether the engine also runs the description graph. ONNX Runtime's was slower
than the torch head on the same levels for every variant in `clidd-bench extract` here (480x640,
1024 keypoints, 1 thread, loaded 2-core CPU: A48 1.5 vs 1.0 ms, S64 12.1 vs 5.1, M64 11.7 vs
7.3, L64 16.8 vs 11.0, G128 77.7 vs 77.3), so with it the head stays torch; OpenVINO's was
faster for the large variants (G128 56.1 vs 77.3 ms, U128 73.9 vs 101.7) and is kept.

``selects_keypoints``: whether the engine's dense graphs also select the keypoints (NMS,
border, top-k: export.Selection). Faster in ONNX Runtime than torch's selection on its logits,
slower in OpenVINO (docs/bench/engine_graph.md: A48 and M64 at 640x480, 1024 keypoints,
1 thread, three runs: 0.8-2.2 ms per frame saved in ONNX Runtime, 0.1-1.1 ms lost in
OpenVINO), so OpenVINO's graphs end at the logits.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .export import DENSE_INPUTS, DESCRIBE_INPUTS


class _Runner:
    """Opens a graph with ``_open(path)`` (-> a callable feeds -> outputs) when first used."""

    describes = True
    selects_keypoints = False

    def __init__(self, paths: dict[str, Path], threads: int):
        self._paths = paths
        self.threads = max(1, int(threads))
        self._graphs: dict[str, object] = {}

    def _graph(self, part: str):
        graph = self._graphs.get(part)
        if graph is None:
            graph = self._graphs[part] = self._open(self._paths[part])
        return graph

    def dense(self, image: np.ndarray) -> list[np.ndarray]:
        """(1, 3 or 1, H, W) float32, (1, H, W, 3) uint8 RGB or (1, H, W) uint8 gray ->
        [logits, level1, level2, level3] (+ [top_scores, top_indices] if the graphs were
        exported with a selection)."""
        if image.dtype == np.uint8:
            part = "dense_rgb8" if image.ndim == 4 else "dense_gray8"
        else:
            part = "dense_gray" if image.shape[1] == 1 else "dense"
        return self._graph(part)({DENSE_INPUTS[0]: image})

    def describe(self, levels: list[np.ndarray], keypoints: np.ndarray) -> np.ndarray:
        return self._graph("describe")(dict(zip(DESCRIBE_INPUTS, (*levels, keypoints))))[0]


class OnnxRuntimeRunner(_Runner):
    engine = "onnxruntime"
    describes = False
    selects_keypoints = True

    def _open(self, path: Path):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = self.threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return lambda feeds: session.run(None, feeds)


_OPENVINO_CORE = None


class OpenVinoRunner(_Runner):
    engine = "openvino"

    def _open(self, path: Path):
        global _OPENVINO_CORE
        import openvino as ov

        if _OPENVINO_CORE is None:
            _OPENVINO_CORE = ov.Core()
        config = {"INFERENCE_NUM_THREADS": self.threads, "INFERENCE_PRECISION_HINT": "f32",
                  "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1}
        request = _OPENVINO_CORE.compile_model(str(path), "CPU", config).create_infer_request()

        def run(feeds):
            result = request.infer(feeds, share_inputs=True)  # outputs copied (ours to keep)
            return [result[i] for i in range(len(result))]

        return run


RUNNERS = {runner.engine: runner for runner in (OnnxRuntimeRunner, OpenVinoRunner)}


def open_runner(engine: str, paths: dict[str, Path], threads: int):
    return RUNNERS[engine](paths, threads)


__all__ = ["OnnxRuntimeRunner", "OpenVinoRunner", "RUNNERS", "open_runner"]
