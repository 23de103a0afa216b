"""`clidd-bench extract`: extraction speed of the nine CLIDD variants beside ORB, SIFT, ALIKED.

Protocol (the paper's runtime table): 480x640 RGB images, ``--keypoints`` budgets (default
1024 and 4096), for every variant on every available device/backend (cpu/torch, cpu/onnxruntime
and cpu/openvino where installed; cuda/torch and cuda/triton when present). The images are the
same for every method of a budget: up to ``FAIR_IMAGES`` validation photographs (resized) on
which ORB finds at least ``FAIR_SHARE`` of the budget, so ORB is timed doing the work it is
asked for (a photo where it finds fewer keypoints flatters its time); each call takes the next
image. With ``--image``, or when ../shared is absent (a synthetic texture), one image. Every
row prints the keypoints found. Each row: one untimed warm-up, then up to ``--repeat`` calls
(at least 3, stopping early when a row has used ``--row-seconds``); latency of the whole call
image -> numpy keypoints + descriptors, FPS = 1000 / mean latency, p50 / p99 (with n calls p99 is
close to the maximum unless n >= 100), and for CLIDD the median of each stage of
``Features.timings_ms`` (preprocess, backbone, detect, postprocess = NMS + top-k, describe;
an engine backend merges stages: backbone = its whole dense graph, detect = 0, and with
onnxruntime postprocess is only the threshold, NMS + top-k being inside the graph).

Baselines in the same run and budget: ORB and SIFT (OpenCV ``nfeatures``, CPU only) and
ALIKED-T16/N16/N32 (kornia with the teacher weights in ../shared/weights/teacher; skipped
when absent).

Peak memory: bytes torch allocates during one call above what was allocated before it
(:func:`.measure.peak_bytes`: CUDA allocator statistics, or the CPU profiler's allocation
events), so blank for OpenCV. Parameters: deployment form (BatchNorm folded).

Counted operations (``count_ops``): ``torch.utils.flop_counter.FlopCounterMode`` counts
convolutions and matrix products (the einsums of the description head become bmm) at 2
FLOPs per multiply-accumulate; it has no formula for ``grid_sample`` or bilinear upsampling,
so those are added here at 4 MACs per output value (the four taps), reported separately as
"sampling". Element-wise ops (ReLU, adds, pooling, NMS, top-k, L2 norm) are not counted. The
paper's "GFLOPs" column matches the counted conv + matmul multiply-accumulates (GMACs) of
the full network with 1024 keypoints, so that is the figure compared with it.

Outputs in ``--out`` (default bench_output/extract): extract.csv, flops.csv, extract.md,
throughput_vs_keypoints.png (log2 axes) and, when accuracy rows exist (``--accuracy``, default
OUT/accuracy.csv written by `clidd-bench accuracy`), accuracy_vs_fps.png (the paper's Fig. 2).
"""
from __future__ import annotations

import argparse
import copy
import itertools
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..model.config import PAPER_GFLOPS, PAPER_PARAMS_M, VARIANTS
from ..report import SHARED_VAL_IMAGES, markdown_table, read_csv, write_csv
from ..timing import percentile, time_calls
from .measure import (
    ALIKED_MODELS,
    OPENCV_BASELINES,
    RUNTIME_SIZE,
    add_baselines_argument,
    line_plot,
    names,
    parse_int_list,
    peak_bytes,
    pyplot,
    row_printer,
    save_figure,
    start_run,
    unknown_baseline,
    variant_list,
    write_report,
)

DEFAULT_OUT = Path("bench_output/extract")
FAIR_IMAGES = 8
FAIR_SHARE = 0.95
STAGES = ("preprocess", "backbone", "detect", "postprocess", "describe")
PAPER_FPS = {"A48": 881.1, "N64": 842.7, "T64": 803.5, "S64": 746.4, "M64": 625.1,
             "L64": 591.4, "G128": 475.4, "E128": 431.3, "U128": 281.4,
             "ALIKED-T16": 52.5, "ALIKED-N16": 31.4, "ALIKED-N32": 29.7}
PAPER_BASELINE_GFLOPS = {"ALIKED-T16": 1.37, "ALIKED-N16": 4.05, "ALIKED-N32": 4.62}
BAR_ALIKED_RATIO = 20.0
BAR_ENGINE_SPEEDUP = 1.3  # M64 on the best CPU engine against torch eager
FIELDS = ("method", "family", "device", "backend", "weights", "keypoints", "keypoints_mean",
          "fps", "p50_ms", "p99_ms", "runs", *[f"{s}_ms" for s in STAGES], "peak_mib",
          "params", "paper_fps")
FLOP_FIELDS = ("method", "keypoints", "backbone_gmacs", "detect_gmacs", "describe_gmacs",
               "gmacs", "sampling_gmacs", "paper_gflops", "ratio_to_paper", "params",
               "paper_mp")
SAMPLING_OPS = ("grid_sampler_2d", "upsample_bilinear2d")


@dataclass
class Subject:
    """One row's method: ``call()`` extracts from the benchmark image, returning
    (number of keypoints, stage timings in ms or {})."""

    method: str
    family: str
    device: str
    backend: str
    weights: str
    call: Callable[[], tuple[int, dict[str, float]]]
    params: int | None = None
    memory_device: torch.device | None = None  # torch methods: peak memory measurable
    extra: dict = field(default_factory=dict)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--variants", default="all",
                        help=f"comma-separated CLIDD variants or 'all' ({', '.join(VARIANTS)})")
    parser.add_argument("--keypoints", default="1024,4096",
                        help="comma-separated keypoint budgets (default 1024,4096)")
    parser.add_argument("--devices", default="auto",
                        help="comma-separated device/backend targets, e.g. cpu/torch,"
                             "cuda/triton; 'auto' = every available one")
    parser.add_argument("--repeat", type=int, default=20, help="most timed calls per row")
    parser.add_argument("--row-seconds", type=float, default=6.0,
                        help="stop timing a row after this long (at least 3 calls)")
    add_baselines_argument(parser)
    parser.add_argument("--random-weights", action="store_true",
                        help="time random CLIDD weights even where shipped ones exist "
                             "(speed does not depend on the values)")
    parser.add_argument("--image", type=Path, default=None,
                        help="benchmark image (default: the first validation photo in "
                             "../shared, else a synthetic texture), resized to 480x640")
    parser.add_argument("--accuracy", type=Path, default=None,
                        help="accuracy.csv from `clidd-bench accuracy` for the accuracy-vs-FPS "
                             "plot (default OUT/accuracy.csv when present)")
    parser.add_argument("--no-flops", action="store_true", help="skip the operation count")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's choice, recorded)")


# ---------------------------------------------------------------------------- operation count

def _bilinear_flops(*args, out_shape=None, **kwargs) -> int:
    """4 multiply-accumulates (2 FLOPs each) per interpolated output value."""
    return 2 * 4 * int(np.prod(out_shape))


def count_ops(fn: Callable[[], object]) -> dict[str, float]:
    """Multiply-accumulates of ``fn()``: {"macs": conv + matmul, "sampling_macs": bilinear}."""
    from torch.utils.flop_counter import FlopCounterMode

    aten = torch.ops.aten
    mapping = {getattr(aten, name): _bilinear_flops for name in SAMPLING_OPS}
    with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        fn()
    per_op = {str(op).split(".")[-1]: flops
              for op, flops in counter.get_flop_counts().get("Global", {}).items()}
    sampling = sum(flops for op, flops in per_op.items() if op in SAMPLING_OPS)
    return {"macs": (sum(per_op.values()) - sampling) / 2, "sampling_macs": sampling / 2}


@torch.no_grad()  # not inference_mode: under it upsampling bypasses the counter
def count_clidd_ops(model, n_keypoints: int,
                    size: tuple[int, int] = RUNTIME_SIZE) -> dict[str, float]:
    """Per-part multiply-accumulates of a CLIDD network at ``size`` with ``n_keypoints``.

    Runs on the meta device (shapes only, no arithmetic); the count does not depend on
    where the keypoints are.
    """
    model = copy.deepcopy(model).to("meta")
    height, width = size
    image = torch.empty(1, 3, height, width, device="meta")
    keypoints = torch.zeros(1, n_keypoints, 2, device="meta")
    levels = []
    parts = {"backbone": count_ops(lambda: levels.extend(model.backbone(image))),
             "detect": count_ops(lambda: model.detect(levels)),
             "describe": count_ops(lambda: model.describe(levels, keypoints, size,
                                                          backend="torch"))}
    counts = {f"{part}_macs": ops["macs"] for part, ops in parts.items()}
    counts["macs"] = sum(ops["macs"] for ops in parts.values())
    counts["sampling_macs"] = sum(ops["sampling_macs"] for ops in parts.values())
    return counts


def flop_rows(variants: list[str], keypoints: list[int]) -> list[dict]:
    from ..model import build_model, count_parameters, fuse_bn

    rows = []
    for variant in variants:
        model = fuse_bn(build_model(variant)).eval()
        params = count_parameters(model)["total"]
        for count in keypoints:
            ops = count_clidd_ops(model, count)
            paper = PAPER_GFLOPS[variant] if count == 1024 else None
            rows.append({
                "method": f"CLIDD-{variant}", "keypoints": count,
                **{f"{part}_gmacs": ops[f"{part}_macs"] / 1e9
                   for part in ("backbone", "detect", "describe")},
                "gmacs": ops["macs"] / 1e9, "sampling_gmacs": ops["sampling_macs"] / 1e9,
                "paper_gflops": paper,
                "ratio_to_paper": ops["macs"] / 1e9 / paper if paper else None,
                "params": params, "paper_mp": PAPER_PARAMS_M[variant][3],
            })
    return rows


# ------------------------------------------------------------------------------ subjects

@dataclass
class BenchImages:
    """The images of one keypoint budget and how they were chosen (for the report)."""

    images: list[np.ndarray]
    source: str


def benchmark_images(path: Path | None, keypoints: int,
                     size: tuple[int, int] = RUNTIME_SIZE) -> BenchImages:
    """``path`` resized to ``size`` (H, W); else the validation photos, resized, on which ORB
    finds >= FAIR_SHARE of ``keypoints`` (at most FAIR_IMAGES, in name order; the photos
    closest to it when none does); else, without ../shared, a synthetic texture."""
    import cv2

    from ..evaluation.methods import opencv_method
    from ..training.data import list_images, load_rgb
    from ..variant_select import timing_image

    height, width = size

    def resized(file: Path) -> np.ndarray:
        return cv2.resize(load_rgb(file), (width, height), interpolation=cv2.INTER_AREA)

    if path is not None:
        return BenchImages([resized(Path(path))], f"{path} resized to {width}x{height}")
    if not SHARED_VAL_IMAGES.is_dir():
        return BenchImages([timing_image(size)], "a synthetic texture (no ../shared)")
    detect = opencv_method("ORB", keypoints).detect
    found = []
    for file in list_images(SHARED_VAL_IMAGES):
        image = resized(file)
        found.append((len(detect(image)[0]), image))
        if sum(count >= FAIR_SHARE * keypoints for count, _ in found) == FAIR_IMAGES:
            break
    fair = [image for count, image in found if count >= FAIR_SHARE * keypoints]
    if fair:
        return BenchImages(fair, f"{len(fair)} validation photos ({width}x{height}) on which "
                                 f"ORB finds >= {FAIR_SHARE:.0%} of {keypoints} keypoints")
    found.sort(key=lambda item: -item[0])
    best = found[:FAIR_IMAGES]
    return BenchImages([image for _, image in best],
                       f"{len(best)} validation photos ({width}x{height}): ORB finds at most "
                       f"{best[0][0]} of {keypoints} keypoints on any of them")


def cycling(images: list[np.ndarray]) -> Callable[[], np.ndarray]:
    """The next image on each call (the same sequence for every method)."""
    sequence = itertools.cycle(images)
    return lambda: next(sequence)


def available_targets() -> list[tuple[str, str]]:
    from ..backends import installed_engines, triton_available

    targets = [("cpu", "torch"), *(("cpu", engine) for engine in installed_engines())]
    if torch.cuda.is_available():
        targets.append(("cuda", "torch"))
        if triton_available():
            targets.append(("cuda", "triton"))
    return targets


def parse_targets(spec: str) -> list[tuple[str, str]]:
    if spec == "auto":
        return available_targets()
    targets = []
    for item in names(spec):
        device, _, backend = item.partition("/")
        targets.append((device, backend or "auto"))
    return targets


def shipped_available(variant: str) -> bool:
    from ..model.weights import load_manifest, shipped_path

    return variant in load_manifest().get("variants", {}) and shipped_path(variant).is_file()


def clidd_subject(variant: str, device: str, backend: str, keypoints: int,
                  images: list[np.ndarray], random_weights: bool,
                  max_image_size: int | None = None) -> Subject:
    from ..extractor import Extractor
    from ..model import count_parameters

    weights = None if not random_weights and shipped_available(variant) else "random"
    extractor = Extractor(variant, weights=weights, device=device, backend=backend,
                          max_keypoints=keypoints, max_image_size=max_image_size)
    image = cycling(images)

    def call():
        features = extractor(image())
        return len(features), features.timings_ms

    return Subject(f"CLIDD-{variant}", "CLIDD", str(extractor.device), extractor.backend,
                   "shipped" if weights is None else "random", call,
                   count_parameters(extractor.model)["total"], extractor.device)


def opencv_subject(name: str, keypoints: int, images: list[np.ndarray]) -> Subject:
    from ..evaluation.methods import opencv_method

    detect = opencv_method(name, keypoints).detect
    image = cycling(images)
    return Subject(name, "OpenCV", "cpu", "opencv", "", lambda: (len(detect(image())[0]), {}))


def aliked_subject(name: str, keypoints: int, images: list[np.ndarray], weights_dir: Path
                   ) -> Subject | None:
    from ..training.teacher import load_aliked, run_teacher

    path = weights_dir / f"{name}.pth"
    if not path.is_file():
        return None
    model = load_aliked(path, name, keypoints)
    image = cycling(images)
    return Subject(name.upper(), "ALIKED", "cpu", "kornia", path.name,
                   lambda: (len(run_teacher(model, image())[0]), {}),
                   sum(p.numel() for p in model.parameters()), torch.device("cpu"))


def baseline_subjects(baselines: list[str], keypoints: int, images: list[np.ndarray],
                      notes: list[str]) -> list[Subject]:
    from ..evaluation.methods import SHARED_TEACHERS

    subjects = []
    for name in baselines:
        if name.upper() in OPENCV_BASELINES:
            subjects.append(opencv_subject(name.upper(), keypoints, images))
        elif name.lower() in ALIKED_MODELS:
            subject = aliked_subject(name.lower(), keypoints, images, SHARED_TEACHERS)
            if subject is None:
                note = f"{name}: skipped, no weights at {SHARED_TEACHERS / (name.lower() + '.pth')}"
                if note not in notes:
                    notes.append(note)
            else:
                subjects.append(subject)
        else:
            raise unknown_baseline(name)
    return subjects


# ------------------------------------------------------------------------------ measuring

def measure_row(subject: Subject, keypoints: int, repeat: int, row_seconds: float) -> dict:
    """One table row: the subject timed (see the module docstring), with what it found."""
    counts, stages = [], []

    def collect(result):
        count, timings = result
        counts.append(count)
        stages.append(timings)

    latencies = time_calls(subject.call, repeat, deadline=time.perf_counter() + row_seconds,
                           min_runs=min(3, repeat), on_result=collect)
    row = {"method": subject.method, "family": subject.family, "device": subject.device,
           "backend": subject.backend, "weights": subject.weights, "keypoints": keypoints,
           "keypoints_mean": float(np.mean(counts)), "fps": 1e3 / statistics.fmean(latencies),
           "p50_ms": percentile(latencies, 50), "p99_ms": percentile(latencies, 99),
           "runs": len(latencies), "params": subject.params,
           "paper_fps": PAPER_FPS.get(subject.method.removeprefix("CLIDD-"))
           if keypoints == 1024 else None}
    for stage in STAGES:
        values = [t[stage] for t in stages if stage in t]
        row[f"{stage}_ms"] = statistics.median(values) if values else None
    if subject.memory_device is not None:
        row["peak_mib"] = peak_bytes(subject.call, subject.memory_device) / 2**20
    return row


def collect_rows(args, notes: list[str], progress: Callable[[dict], None]) -> list[dict]:
    variants = variant_list(args.variants)
    budgets = parse_int_list(args.keypoints)
    baselines = names(args.baselines)
    rows = []
    for keypoints in budgets:
        chosen = benchmark_images(args.image, keypoints)
        notes.append(f"images at {keypoints} keypoints: {chosen.source}")
        for device, backend in parse_targets(args.devices):
            for variant in variants:
                subject = clidd_subject(variant, device, backend, keypoints, chosen.images,
                                        args.random_weights)
                rows.append(measure_row(subject, keypoints, args.repeat, args.row_seconds))
                progress(rows[-1])
        for subject in baseline_subjects(baselines, keypoints, chosen.images, notes):
            rows.append(measure_row(subject, keypoints, args.repeat, args.row_seconds))
            progress(rows[-1])
    return rows


# ------------------------------------------------------------------------------ reporting

TABLE_COLUMNS = (("method", "method", ""), ("device/backend", "target", ""),
                 ("weights", "weights", ""), ("kp", "keypoints", "d"),
                 ("kp found", "keypoints_mean", ".0f"), ("FPS", "fps", ".1f"),
                 ("p50 ms", "p50_ms", ".1f"), ("p99 ms", "p99_ms", ".1f"), ("n", "runs", "d"),
                 ("pre", "preprocess_ms", ".1f"), ("backbone", "backbone_ms", ".1f"),
                 ("detect", "detect_ms", ".1f"), ("post", "postprocess_ms", ".1f"),
                 ("describe", "describe_ms", ".1f"), ("peak MiB", "peak_mib", ".1f"),
                 ("params", "params", ",d"), ("paper FPS (Orin NX, TensorRT)", "paper_fps", ".1f"))
FLOP_COLUMNS = (("method", "method", ""), ("kp", "keypoints", "d"),
                ("backbone GMACs", "backbone_gmacs", ".4f"), ("detect", "detect_gmacs", ".4f"),
                ("describe", "describe_gmacs", ".4f"), ("total GMACs", "gmacs", ".3f"),
                ("paper GFLOPs", "paper_gflops", ".2f"),
                ("counted / paper", "ratio_to_paper", ".2f"),
                ("+ sampling GMACs", "sampling_gmacs", ".4f"),
                ("params (deploy)", "params", ",d"), ("paper MP", "paper_mp", "g"))


def extract_table(rows: list[dict]) -> str:
    shown = [{**row, "target": f"{row['device']}/{row['backend']}"} for row in rows]
    return markdown_table(shown, TABLE_COLUMNS)


def flop_table(rows: list[dict]) -> str:
    return markdown_table(rows, FLOP_COLUMNS)


def _fastest(rows: list[dict], method: str, keypoints: int, device: str = "cpu",
             backend: str | None = None) -> dict | None:
    """The fastest row of ``method`` (over its backends, or on ``backend``)."""
    return max((r for r in rows if r["method"] == method and int(r["keypoints"]) == keypoints
                and r["device"] == device and backend in (None, r.get("backend"))),
               key=lambda r: float(r["fps"]), default=None)


def _target(row: dict) -> str:
    return f" on {row['backend']}" if row.get("backend") else ""


def accuracy_by_method(accuracy: list[dict]) -> dict[str, dict]:
    """MHA@3 etc. of the synthetic-homography rows at the default setting, by method name."""
    return {r["method"]: r for r in accuracy
            if r.get("dataset") == "synthetic" and r.get("setting") == "default"}


def _speedup_bar(claim: str, fast: dict, slow: dict, slow_label: str, bar: float,
                 ratio_format: str) -> str:
    """'claim: met (F[ on backend] vs S label = Rx)', NOT met below ``bar``."""
    ratio = float(fast["fps"]) / float(slow["fps"])
    return (f"{claim}: {'met' if ratio >= bar else 'NOT met'} ({float(fast['fps']):.1f}"
            f"{_target(fast)} vs {float(slow['fps']):.1f}{slow_label} = "
            f"{format(ratio, ratio_format)}x)")


def check_bars(rows: list[dict], accuracy: list[dict]) -> list[str]:
    """The issue's bars at 1024 keypoints on the CPU, as 'met' / 'NOT met' lines with figures;
    each CLIDD variant at its fastest backend."""
    lines = []
    a48, n32, orb = (_fastest(rows, m, 1024) for m in ("CLIDD-A48", "ALIKED-N32", "ORB"))
    if a48 and n32:
        lines.append(_speedup_bar(f"A48 >= {BAR_ALIKED_RATIO:g}x the FPS of ALIKED-N32", a48,
                                  n32, " FPS", BAR_ALIKED_RATIO, ".1f"))
    else:
        lines.append("A48 vs ALIKED-N32: not measured (row missing)")
    if a48 and orb:
        fast = float(a48["fps"]) >= float(orb["fps"])
        text = (f"A48 FPS >= ORB FPS at 1024 keypoints: {'met' if fast else 'NOT met'} "
                f"({float(a48['fps']):.1f}{_target(a48)} vs {float(orb['fps']):.1f} FPS, ORB "
                f"found {float(orb.get('keypoints_mean') or 0):.0f} keypoints per image)")
        scores = accuracy_by_method(accuracy)
        if "CLIDD-A48" in scores and "ORB" in scores:
            mine, theirs = (float(scores[m]["MHA@3"]) for m in ("CLIDD-A48", "ORB"))
            weights = scores["CLIDD-A48"].get("weights", "")
            text += (f"; MHA@3 A48 {mine:.1f} vs ORB {theirs:.1f}: "
                     f"{'higher' if mine > theirs else 'NOT higher'} ({weights} A48 weights)")
        else:
            text += "; MHA@3 comparison: no accuracy rows for A48 and ORB"
        lines.append(text)
    else:
        lines.append("A48 vs ORB: not measured (row missing)")
    m64, m64_torch = _fastest(rows, "CLIDD-M64", 1024), _fastest(rows, "CLIDD-M64", 1024,
                                                                 backend="torch")
    if m64 and m64_torch and m64 is not m64_torch:
        lines.append(_speedup_bar(f"M64 >= {BAR_ENGINE_SPEEDUP:g}x its torch FPS", m64,
                                  m64_torch, " on torch", BAR_ENGINE_SPEEDUP, ".2f"))
    else:
        lines.append("M64 engine vs torch: not measured (no faster backend row, or rows missing)")
    return lines


def plot_throughput(rows: list[dict], path: Path) -> None:
    lines: dict[str, list[tuple[float, float]]] = {}
    for row in rows:
        label = f"{row['method']} ({row['device']}/{row['backend']})"
        lines.setdefault(label, []).append((int(row["keypoints"]), float(row["fps"])))
    line_plot(lines, path, xlabel="keypoints (budget)",
              ylabel="FPS (480x640, full extraction)", title="Throughput vs keypoints", base=2)


def plot_accuracy_vs_fps(rows: list[dict], accuracy: list[dict], path: Path) -> bool:
    """MHA@3 (synthetic homographies) against CPU FPS at 1024 keypoints; False if no pairs."""
    scores = accuracy_by_method(accuracy)
    points = [(float(r["fps"]), float(scores[r["method"]]["MHA@3"]), r["method"],
               scores[r["method"]].get("weights", ""))
              for r in rows if int(r["keypoints"]) == 1024 and r["device"] == "cpu"
              and r["method"] in scores]
    if not points:
        return False
    fig, ax = pyplot().subplots(figsize=(7, 5))
    for fps, mha, method, weights in points:
        colour = "tab:red" if method.startswith("CLIDD") else "tab:blue"
        ax.scatter(fps, mha, color=colour)
        label = method if weights in ("", "shipped") or not method.startswith("CLIDD") \
            else f"{method} ({weights})"
        ax.annotate(label, (fps, mha), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("FPS (CPU, 480x640, 1024 keypoints)")
    ax.set_ylabel("MHA@3 (%), synthetic homographies")
    ax.set_title("Accuracy vs speed")
    ax.grid(True, which="both", alpha=0.3)
    save_figure(fig, path)
    return True


PROGRESS = ("{method:<12} {device}/{backend:<11} kp {keypoints:>5} found {keypoints_mean:6.0f}"
            "  {fps:8.1f} FPS  p50 {p50_ms:8.1f} ms  n {runs}")


def execute(args: argparse.Namespace) -> dict:
    """Measure, write the outputs into ``args.out`` and print; raises on bad arguments."""
    out, header = start_run(args, DEFAULT_OUT)
    notes: list[str] = []
    rows = collect_rows(args, notes, row_printer(PROGRESS))
    variants = sorted({r["method"].removeprefix("CLIDD-") for r in rows
                       if r["family"] == "CLIDD"}, key=list(VARIANTS).index)
    flops = [] if args.no_flops else flop_rows(variants, parse_int_list(args.keypoints))
    accuracy_path = args.accuracy or out / "accuracy.csv"
    accuracy = read_csv(accuracy_path) if accuracy_path.is_file() else []
    write_csv(out / "extract.csv", rows, FIELDS)
    if flops:
        write_csv(out / "flops.csv", flops, FLOP_FIELDS)
    plot_throughput(rows, out / "throughput_vs_keypoints.png")
    plotted = plot_accuracy_vs_fps(rows, accuracy, out / "accuracy_vs_fps.png")
    if not plotted:
        notes.append(f"accuracy_vs_fps.png not drawn: no accuracy rows in {accuracy_path}")
    bars = check_bars(rows, accuracy)
    sections = [extract_table(rows), ""]
    if flops:
        sections += ["Counted multiply-accumulates (480x640, deployment form):", "",
                     flop_table(flops), ""]
    sections += ["Bars (CPU, 1024 keypoints, this run):", "", *[f"- {b}" for b in bars], ""]
    sections += [f"- {n}" for n in notes]
    write_report(out / "extract.md", "clidd-bench extract", header, sections)
    print("\n" + extract_table(rows))
    if flops:
        print("\n" + flop_table(flops))
    print("\n" + "\n".join([*bars, *notes]))
    print(f"\nwrote {out}/ (extract.csv, extract.md, {'flops.csv, ' if flops else ''}"
          f"throughput_vs_keypoints.png{', accuracy_vs_fps.png' if plotted else ''})")
    return {"rows": rows, "flops": flops, "bars": bars, "notes": notes, "header": header,
            "accuracy_plot": plotted}


def run(args: argparse.Namespace) -> int:
    execute(args)
    return 0
