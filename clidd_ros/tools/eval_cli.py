"""`clidd-eval`: accuracy of CLIDD variants side by side with ORB, SIFT and ALIKED.

  clidd-eval --variant A48 [--weights FILE] --images DIR [--baselines ORB,SIFT,aliked-n32]
      synthetic-homography evaluation (MHA@1/3/5, precision@3px, inliers)
  clidd-eval vo ...   (visual-odometry front-end evaluation, see `clidd-eval vo --help`)
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from ..model.config import VARIANTS

BASELINES = ("ORB", "SIFT", "aliked-t16", "aliked-n16", "aliked-n32")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", action="append", default=None,
                        help=f"CLIDD variant(s) to evaluate ({', '.join(VARIANTS)} or 'all'); "
                             "repeat the flag for several")
    parser.add_argument("--weights", action="append", default=None,
                        help="weights file(s), one per --variant (default: shipped)")
    parser.add_argument("--images", required=True, type=Path, help="folder of photographs")
    parser.add_argument("--baselines", default="",
                        help=f"comma-separated rows among {', '.join(BASELINES)}")
    parser.add_argument("--subpixel", action="store_true",
                        help="add a row per CLIDD variant with sub-pixel keypoint refinement")
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="use only the first N images")
    parser.add_argument("--out", type=Path, default=None, help="write results.csv/.json here")
    return parser


def _rows(args) -> list:
    from ..evaluation.methods import aliked_method, clidd_method, opencv_method

    variants = args.variant or []
    if variants == ["all"]:
        variants = list(VARIANTS)
    weights = args.weights or [None] * len(variants)
    if len(weights) != len(variants):
        raise SystemExit("give one --weights per --variant (or none)")
    methods = []
    for variant, path in zip(variants, weights):
        methods.append(clidd_method(variant, path, args.max_keypoints))
        if args.subpixel:
            methods.append(clidd_method(variant, path, args.max_keypoints, subpixel=True))
    for name in filter(None, (b.strip() for b in args.baselines.split(","))):
        if name.upper() in ("ORB", "SIFT"):
            methods.append(opencv_method(name.upper(), args.max_keypoints))
        elif name.lower() in BASELINES:
            methods.append(aliked_method(name.lower(), args.max_keypoints))
        else:
            raise SystemExit(f"unknown baseline {name!r}; choose among {', '.join(BASELINES)}")
    return methods


def run_homography(args) -> int:
    from ..evaluation.homography import evaluate_pairs, synthetic_pairs

    pairs = synthetic_pairs(args.images, seed=args.seed)[: args.limit]
    methods = _rows(args)
    if not methods:
        print("nothing to evaluate: give --variant and/or --baselines", file=sys.stderr)
        return 2
    results = []
    header = f"{'method':<28}{'MHA@1':>7}{'MHA@3':>7}{'MHA@5':>7}{'prec@3':>8}{'match':>7}" \
             f"{'inl':>6}{'s/pair':>8}"
    print(f"{len(pairs)} synthetic pairs from {args.images} (seed {args.seed}), "
          f"{args.max_keypoints} keypoints, MNN + USAC_MAGSAC")
    print(header)
    for method in methods:
        start = time.perf_counter()
        row = {"method": method.name, **evaluate_pairs(method, pairs)}
        row["seconds_per_pair"] = (time.perf_counter() - start) / max(len(pairs), 1)
        results.append(row)
        print(f"{row['method']:<28}{row['MHA@1']:>7.1f}{row['MHA@3']:>7.1f}{row['MHA@5']:>7.1f}"
              f"{row['precision@3']:>8.1f}{row['matches']:>7.0f}{row['inliers']:>6.0f}"
              f"{row['seconds_per_pair']:>8.2f}", flush=True)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(results, indent=2))
        with open(args.out / "results.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, list(results[0]))
            writer.writeheader()
            writer.writerows(results)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "vo":
        from .eval_vo import main as vo_main

        return vo_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return run_homography(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"clidd-eval: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
