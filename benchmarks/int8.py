#!/usr/bin/env python3
"""int8 post-training quantisation of the dense graph: speed and agreement with f32.

    .venv/bin/python benchmarks/int8.py [--variants A48,M64] [--calibration 32] [--calls 40]

For each variant: the dense graph (image -> logits and the three levels, 640x480, shipped
weights, BatchNorm folded) as the engine cache exports it, quantised by ONNX Runtime's own
static quantiser (QDQ, per-channel int8 weights, uint8 activations, MinMax calibration) on
``--calibration`` photos of ../shared/data/images/train only. Then, on the 8 validation photos
`clidd-bench extract` uses (640x480, ORB finds >= 95 % of 1024 keypoints on them):

- speed: f32 and int8 graphs in ONNX Runtime and in OpenVINO (which runs the QDQ graph as
  int8), one thread, the candidates called in turn (``--calls`` rounds), medians;
- agreement: the largest logit error, and how many of the int8 graph's 1024 keypoints
  (the Extractor's selection: NMS radius 2, border, top-k) lie within 1 px of an f32 one.

A graph whose keypoints move is not offered: it would lose repeatability before any matching.
Prints a markdown table (docs/bench/int8.md).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

from clidd_ros.runtime import configure_openmp

configure_openmp()

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from clidd_ros.benchmarks.extract import benchmark_images  # noqa: E402
from clidd_ros.engines.cache import cached_graphs  # noqa: E402
from clidd_ros.extractor import Extractor, image_to_tensor  # noqa: E402
from clidd_ros.model.postprocess import select_keypoints  # noqa: E402
from clidd_ros.report import machine_lines, markdown_table  # noqa: E402
from clidd_ros.timing import time_in_turn  # noqa: E402

SIZE = (480, 640)
KEYPOINTS = 1024
TRAIN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "images" / "train"


def network_input(rgb: np.ndarray) -> np.ndarray:
    return image_to_tensor(rgb).numpy()


def calibration_images(count: int) -> list[np.ndarray]:
    files = sorted(p for p in TRAIN.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    step = max(1, len(files) // count)
    images = []
    for path in files[::step][:count]:
        bgr = cv2.resize(cv2.imread(str(path)), SIZE[::-1], interpolation=cv2.INTER_AREA)
        images.append(network_input(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    return images


def quantise(src: Path, dst: Path, calibration: list[np.ndarray]) -> None:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._feeds = iter([{"image": image} for image in calibration])

        def get_next(self):
            return next(self._feeds, None)

    prepared = dst.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(prepared))
    quantize_static(str(prepared), str(dst), Reader(), quant_format=QuantFormat.QDQ,
                    per_channel=True, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8)


def sessions(path: Path) -> dict:
    import onnxruntime as ort
    import openvino as ov

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    compiled = ov.Core().compile_model(str(path), "CPU", {
        "INFERENCE_NUM_THREADS": 1, "INFERENCE_PRECISION_HINT": "f32", "NUM_STREAMS": 1})
    request = compiled.create_infer_request()

    def run_openvino(image):
        request.infer([image])
        return [request.get_output_tensor(i).data.copy() for i in range(len(compiled.outputs))]

    return {"onnxruntime": lambda image: session.run(None, {"image": image}),
            "openvino": run_openvino}


def keypoints(logits: np.ndarray) -> torch.Tensor:
    (points, _), = select_keypoints(torch.from_numpy(logits), KEYPOINTS, 2)
    return points


def measure(variant: str, images: list[np.ndarray], calibration: list[np.ndarray],
            folder: Path, calls: int) -> list[dict]:
    extractor = Extractor(variant, device="cpu", backend="torch")
    paths, _ = cached_graphs(extractor.model, SIZE, root=folder)
    int8 = folder / f"{variant}_int8.onnx"
    quantise(paths["dense"], int8, calibration)
    f32, q8 = sessions(paths["dense"]), sessions(int8)
    agreement, logit_error = {}, {}
    for engine in f32:
        shared, errors = [], []
        for image in images:
            reference, quantised = f32[engine](image)[0], q8[engine](image)[0]
            errors.append(float(np.abs(reference - quantised).max()))
            a, b = keypoints(reference), keypoints(quantised)
            shared.append(float((torch.cdist(b, a).min(1).values <= 1.0).float().mean()))
        agreement[engine], logit_error[engine] = statistics.mean(shared), max(errors)
    latencies = time_in_turn(
        {f"{precision} {engine}": lambda index, run=run: run(images[index % len(images)])
         for precision, graphs in (("f32", f32), ("int8", q8)) for engine, run in graphs.items()},
        calls)
    rows = []
    for engine in ("onnxruntime", "openvino"):
        f32_ms = statistics.median(latencies[f"f32 {engine}"])
        q8_ms = statistics.median(latencies[f"int8 {engine}"])
        rows.append({"variant": variant, "engine": engine, "f32": f32_ms, "int8": q8_ms,
                     "speedup": f32_ms / q8_ms, "error": logit_error[engine],
                     "shared": 100 * agreement[engine]})
    return rows


COLUMNS = (("variant", "variant", ""), ("engine", "engine", ""),
           ("dense f32 ms", "f32", ".2f"), ("dense int8 ms", "int8", ".2f"),
           ("int8 speed-up", "speedup", ".2f"), ("max logit error", "error", ".2f"),
           ("int8 keypoints within 1 px of f32 (%)", "shared", ".1f"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="A48,M64")
    parser.add_argument("--calibration", type=int, default=32)
    parser.add_argument("--calls", type=int, default=40)
    args = parser.parse_args(argv)
    if not TRAIN.is_dir():
        print(f"int8.py: {TRAIN} is absent (calibration uses the training photos only)",
              file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    bench = benchmark_images(None, KEYPOINTS, SIZE)
    images = [network_input(rgb) for rgb in bench.images]
    calibration = calibration_images(args.calibration)
    print("\n".join(f"- {line}" for line in [f"`{' '.join(sys.argv)}`", *machine_lines(),
                                              f"image: {bench.source}",
                                              f"calibration: {len(calibration)} photos of "
                                              f"{TRAIN.name}/"]))
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for variant in args.variants.split(","):
            rows += measure(variant, images, calibration, Path(folder), args.calls)
            print(f"measured {variant}", file=sys.stderr, flush=True)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"- load average (1/5/15 min) at the end: {load}\n")
    print(markdown_table(rows, COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
