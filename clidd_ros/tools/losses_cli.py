"""`clidd-train losses`: the training losses of weights files on pairs of the training
photographs and of held-out ones, pair for pair the same for every file.

  clidd-train losses --variant V [--weights FILE] ... --cache TRAIN.npz
      --held-out HELD.npz [--held-out-images DIR] [--pairs 60] [--out results.json]

A held-out loss well above the training one means the network learnt the photographs, not
the task (more photographs or regularisation would help); equal losses mean it did not, and
a gap on real scenes lies elsewhere. A missing --held-out cache is built from
--held-out-images with the teacher (one 384-px crop per photograph, seed 0).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..model.config import VARIANTS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-train losses", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", required=True, action="append", choices=list(VARIANTS),
                        help="repeat for several files")
    parser.add_argument("--weights", action="append", default=[],
                        help="one per --variant (default: the shipped files)")
    parser.add_argument("--cache", required=True,
                        help="teacher cache of the training photographs (commas join several)")
    parser.add_argument("--held-out", required=True, type=Path,
                        help="teacher cache of photographs no run trained on")
    parser.add_argument("--held-out-images", type=Path, default=None,
                        help="build --held-out from these photographs when it is missing")
    parser.add_argument("--teacher", type=Path, default=None,
                        help="ALIKED-N32 weights, to build --held-out")
    parser.add_argument("--pairs", type=int, default=60, help="pairs per cache")
    parser.add_argument("--keypoints", type=int, default=1024,
                        help="teacher keypoints per crop")
    parser.add_argument("--seed", type=int, default=0, help="draws the pairs")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.weights and len(args.weights) != len(args.variant):
        parser.error(f"give one --weights per --variant ({len(args.variant)}), "
                     f"got {len(args.weights)}")
    if args.pairs < 1:
        parser.error(f"--pairs must be at least 1, got {args.pairs}")
    missing = [f for f in args.cache.split(",") if not Path(f).is_file()]
    if missing:
        parser.error(f"no such cache: {', '.join(missing)}")
    if not args.held_out.is_file() and args.held_out_images is None:
        parser.error(f"no such cache: {args.held_out} (give --held-out-images to build it)")
    import torch

    from ..model import build_model, get_config
    from ..model.weights import WeightsError, load_into, read_state_dict, sha256_of, shipped_path
    from ..training.teacher import TeacherCache, build_cache
    from ..training.trainer import pair_losses

    torch.set_num_threads(args.threads)
    if not args.held_out.is_file():
        from .train_cli import DEFAULT_TEACHER

        build_cache(args.held_out_images, args.teacher or DEFAULT_TEACHER, args.held_out,
                    crop_size=384, crops_per_image=1, seed=0)
    caches = {"training": TeacherCache(args.cache), "held_out": TeacherCache(args.held_out)}
    files = args.weights or [str(shipped_path(v)) for v in args.variant]
    rows = []
    for variant, path in zip(args.variant, files, strict=True):
        model = build_model(get_config(variant))
        try:
            load_into(model, read_state_dict(path), path)
        except (WeightsError, OSError) as exc:
            print(f"clidd-train losses: {exc}", file=sys.stderr)
            return 2
        label = path if args.weights else f"shipped {Path(path).name}"
        row = {"variant": variant, "weights": label, "weights_sha256": sha256_of(path)}
        for split, cache in caches.items():
            row[split] = pair_losses(model, cache, args.pairs, args.keypoints, args.seed)
        rows.append(row)
        train, held = row["training"], row["held_out"]
        print(f"{variant} {label}: DS training {train['ds_mean']:.3f} held-out "
              f"{held['ds_mean']:.3f} (median {train['ds_median']:.3f} / "
              f"{held['ds_median']:.3f}), US {train['us_mean']:.3f} / {held['us_mean']:.3f}",
              flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"caches": {"training": args.cache,
                                                   "held_out": str(args.held_out)},
                                        "seed": args.seed, "keypoints": args.keypoints,
                                        "rows": rows}, indent=1))
    return 0
