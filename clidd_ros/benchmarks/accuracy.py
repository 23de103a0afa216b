"""`clidd-bench accuracy`: homography accuracy of CLIDD beside ORB, SIFT and ALIKED.

Metrics (``evaluation.homography``): MHA@1/3/5 (% of pairs whose mean corner error of the
USAC_MAGSAC homography is <= t px), matching precision@3 px, mean matches and inliers, every
method matched by mutual nearest neighbours.

Datasets:
  (a) ``synthetic``: one random homography + photometric change per photo of ``--images``
      (default ../shared/data/images/val), at 480x640.
  (b) ``hpatches-i`` / ``hpatches-v`` / ``hpatches-all``: a folder in HPatches layout given by
      ``--hpatches`` (``SEQ/1.ppm ... 6.ppm`` and ``SEQ/H_1_2 ... H_1_6``, the homography from
      image 1 to image k as 3 rows of text; ``i_*`` = illumination, ``v_*`` = viewpoint
      sequences), pairs (1, k) at native resolution.
  (c) ``--dense``: the paper's density table on the synthetic pairs for CLIDD variants:
      4096 keypoints with NMS (r=2), 4096 NMS-free, 10000 NMS-free (nms_radius=0).

CLIDD rows use the shipped weights; variants without them are skipped (say so) unless
``--random-weights`` labels random ones (which measure only the tool, not CLIDD).
Writes accuracy.csv and accuracy.md into ``--out`` (default bench_output/accuracy).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..model.config import VARIANTS
from ..report import SHARED_VAL_IMAGES, markdown_table, write_csv
from .measure import (
    ALIKED_MODELS,
    OPENCV_BASELINES,
    add_baselines_argument,
    bullets,
    names,
    row_printer,
    start_run,
    unknown_baseline,
    variant_list,
    write_report,
)

DEFAULT_OUT = Path("bench_output/accuracy")
HPATCHES_TARGETS = range(2, 7)  # image k of the pairs (1, k)
DENSE_SETTINGS = (("4096 NMS r=2", 4096, 2), ("4096 NMS-free", 4096, 0),
                  ("10000 NMS-free", 10000, 0))
METRICS = ("MHA@1", "MHA@3", "MHA@5", "precision@3", "matches", "inliers")
FIELDS = ("method", "weights", "dataset", "setting", "keypoints", "nms_radius", *METRICS,
          "pairs", "seconds_per_pair")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--variants", default="all",
                        help=f"comma-separated CLIDD variants, 'all' or '' ({', '.join(VARIANTS)})")
    add_baselines_argument(parser)
    parser.add_argument("--images", default=None,
                        help="photo folder for synthetic pairs (default ../shared/data/images/"
                             "val when present; 'none' to skip)")
    parser.add_argument("--limit", type=int, default=None, help="use only the first N photos")
    parser.add_argument("--hpatches", type=Path, default=None,
                        help="folder in HPatches layout (SEQ/1.ppm..6.ppm, SEQ/H_1_2..H_1_6)")
    parser.add_argument("--dense", action="store_true",
                        help="also the NMS vs NMS-free density setting (CLIDD rows only)")
    parser.add_argument("--dense-variants", default=None,
                        help="variants for --dense (default: the --variants list)")
    parser.add_argument("--keypoints", type=int, default=1024, help="keypoint budget")
    parser.add_argument("--random-weights", action="store_true",
                        help="evaluate random CLIDD weights where none are shipped (labelled)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic pairs")


# ------------------------------------------------------------------------------ HPatches

def hpatches_sequences(root: Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"HPatches folder not found: {root}")
    sequences = sorted(p for p in root.iterdir() if p.is_dir() and (p / "1.ppm").is_file())
    if not sequences:
        raise FileNotFoundError(f"no HPatches sequences (SEQ/1.ppm) in {root}")
    return sequences


def hpatches_pairs(sequence: Path) -> list:
    """Pairs (1, k), k = 2..6, of one sequence, with H_1_k mapping image 1 to image k."""
    from ..evaluation.homography import HomographyPair
    from ..training.data import load_rgb

    for name in ["1.ppm", *[f"{k}.ppm" for k in HPATCHES_TARGETS],
                 *[f"H_1_{k}" for k in HPATCHES_TARGETS]]:
        if not (sequence / name).is_file():
            raise FileNotFoundError(f"HPatches sequence {sequence} lacks {name}")
    reference = load_rgb(sequence / "1.ppm")
    pairs = []
    for k in HPATCHES_TARGETS:
        homography = np.loadtxt(sequence / f"H_1_{k}")
        if homography.shape != (3, 3):
            raise ValueError(f"{sequence / f'H_1_{k}'} is not a 3x3 matrix")
        pairs.append(HomographyPair(f"{sequence.name}/1-{k}", reference,
                                    load_rgb(sequence / f"{k}.ppm"), homography))
    return pairs


def combine(results: list[dict]) -> dict:
    """Per-group results -> the result over all their pairs (every metric is a per-pair mean,
    so the pair-weighted mean is exact)."""
    pairs = sum(r["pairs"] for r in results)
    if pairs == 0:
        raise ValueError("no pairs to combine")
    merged = {m: sum(r[m] * r["pairs"] for r in results) / pairs for m in METRICS}
    merged["pairs"] = pairs
    merged["seconds"] = sum(r.get("seconds", 0.0) for r in results)
    return merged


def evaluate_hpatches(method, root: Path) -> dict[str, dict]:
    """{"hpatches-i": ..., "hpatches-v": ..., "hpatches-all": ...} (groups present only)."""
    from ..evaluation.homography import evaluate_pairs

    groups: dict[str, list[dict]] = {"i": [], "v": []}
    for sequence in hpatches_sequences(root):
        start = time.perf_counter()
        result = evaluate_pairs(method, hpatches_pairs(sequence))
        result["seconds"] = time.perf_counter() - start
        groups.setdefault(sequence.name.split("_")[0], []).append(result)
    out = {f"hpatches-{g}": combine(rs) for g, rs in groups.items() if rs and g in ("i", "v")}
    out["hpatches-all"] = combine([r for rs in groups.values() for r in rs])
    return out


# ------------------------------------------------------------------------------ methods

def clidd_methods(variants: list[str], random_weights: bool, keypoints: int, nms_radius: int,
                  notes: list[str]) -> list[tuple[object, str]]:
    """(Method named CLIDD-V, weights label) per variant that has usable weights."""
    from ..evaluation.methods import clidd_method
    from .extract import shipped_available

    methods = []
    for variant in variants:
        if shipped_available(variant):
            weights, label = None, "shipped"
        elif random_weights:
            weights, label = "random", "random"
        else:
            note = f"CLIDD-{variant}: skipped, no shipped weights (--random-weights to force)"
            if note not in notes:
                notes.append(note)
            continue
        method = clidd_method(variant, weights, keypoints, nms_radius=nms_radius)
        method.name = f"CLIDD-{variant}"
        methods.append((method, label))
    return methods


def baseline_methods(baselines: list[str], keypoints: int, notes: list[str]
                     ) -> list[tuple[object, str]]:
    from ..evaluation.methods import SHARED_TEACHERS, aliked_method, opencv_method

    methods = []
    for name in baselines:
        if name.upper() in OPENCV_BASELINES:
            methods.append((opencv_method(name.upper(), keypoints), ""))
        elif name.lower() in ALIKED_MODELS:
            path = SHARED_TEACHERS / f"{name.lower()}.pth"
            if path.is_file():
                methods.append((aliked_method(name.lower(), keypoints), path.name))
            else:
                notes.append(f"{name}: skipped, no weights at {path}")
        else:
            raise unknown_baseline(name)
    return methods


# ------------------------------------------------------------------------------ running

def _synthetic_folder(spec: str | None) -> Path | None:
    if spec == "none":
        return None
    if spec is None:
        return SHARED_VAL_IMAGES if SHARED_VAL_IMAGES.is_dir() else None
    return Path(spec)


def collect_rows(args, notes: list[str], progress) -> list[dict]:
    from ..evaluation.homography import evaluate_pairs, synthetic_pairs

    variants = variant_list(args.variants)
    folder = _synthetic_folder(args.images)
    synthetic = synthetic_pairs(folder, seed=args.seed)[: args.limit] if folder else []
    if folder is None:
        notes.append("synthetic pairs skipped: no photo folder (--images)")
    if not synthetic and args.hpatches is None:
        raise ValueError("nothing to evaluate on: give --images (a photo folder) and/or "
                         "--hpatches")
    methods = [(m, w, "default", args.keypoints, 2) for m, w in
               clidd_methods(variants, args.random_weights, args.keypoints, 2, notes)]
    methods += [(m, w, "default", args.keypoints, None)
                for m, w in baseline_methods(names(args.baselines), args.keypoints, notes)]
    rows = []

    def add(method, weights, dataset, setting, keypoints, nms, result):
        rows.append({"method": method.name, "weights": weights, "dataset": dataset,
                     "setting": setting, "keypoints": keypoints, "nms_radius": nms,
                     **{m: result[m] for m in METRICS}, "pairs": result["pairs"],
                     "seconds_per_pair": result["seconds"] / max(result["pairs"], 1)})
        progress(rows[-1])

    def on_synthetic(method, weights, setting, keypoints, nms):
        start = time.perf_counter()
        result = evaluate_pairs(method, synthetic)
        result["seconds"] = time.perf_counter() - start
        add(method, weights, "synthetic", setting, keypoints, nms, result)

    for method, weights, setting, keypoints, nms in methods:
        if synthetic:
            on_synthetic(method, weights, setting, keypoints, nms)
        if args.hpatches is not None:
            for dataset, result in evaluate_hpatches(method, args.hpatches).items():
                add(method, weights, dataset, setting, keypoints, nms, result)
    if args.dense:
        if not synthetic:
            raise ValueError("--dense runs on the synthetic pairs: give --images")
        dense = variant_list(args.dense_variants) if args.dense_variants is not None \
            else variants
        for setting, keypoints, nms in DENSE_SETTINGS:
            for method, weights in clidd_methods(dense, args.random_weights, keypoints, nms,
                                                 notes):
                on_synthetic(method, weights, setting, keypoints, nms)
    return rows


COLUMNS = (("method", "method", ""), ("weights", "weights", ""), ("dataset", "dataset", ""),
           ("setting", "setting", ""), ("kp", "keypoints", "d"), ("MHA@1", "MHA@1", ".1f"),
           ("MHA@3", "MHA@3", ".1f"), ("MHA@5", "MHA@5", ".1f"),
           ("prec@3", "precision@3", ".1f"), ("matches", "matches", ".0f"),
           ("inliers", "inliers", ".0f"), ("pairs", "pairs", "d"),
           ("s/pair", "seconds_per_pair", ".2f"))


def accuracy_table(rows: list[dict]) -> str:
    return markdown_table(rows, COLUMNS)


PROGRESS = ("{method:<12} {dataset:<13} {setting:<15} MHA@3 {MHA@3:5.1f}  "
            "prec@3 {precision@3:5.1f}  {pairs} pairs")
PROTOCOL = ("MNN matching, USAC_MAGSAC (3 px), MHA@t = % of pairs with mean corner error "
            "<= t px")


def execute(args: argparse.Namespace) -> dict:
    """Evaluate, write the outputs into ``args.out`` and print; raises on bad arguments."""
    out, header = start_run(args, DEFAULT_OUT)
    notes: list[str] = []
    rows = collect_rows(args, notes, row_printer(PROGRESS))
    write_csv(out / "accuracy.csv", rows, FIELDS)
    write_report(out / "accuracy.md", "clidd-bench accuracy", [*header, PROTOCOL],
                 [accuracy_table(rows), "", *bullets(notes)])
    print("\n" + accuracy_table(rows))
    print("\n".join(notes))
    print(f"\nwrote {out}/ (accuracy.csv, accuracy.md)")
    return {"rows": rows, "notes": notes, "header": header}


def run(args: argparse.Namespace) -> int:
    execute(args)
    return 0
