"""`clidd-train pack`: a compact copy of teacher caches for a machine that can be handed only a
few tens of MB (JPEG crops, float16 keypoints, descriptors only on request)."""
from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="clidd-train pack", description=__doc__)
    parser.add_argument("--cache", required=True, help="teacher caches, joined with commas")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--jpeg-quality", type=int, default=90)
    parser.add_argument("--descriptors", action="store_true",
                        help="keep the teacher descriptors (the OP loss needs them)")
    args = parser.parse_args(argv)
    missing = [f for f in args.cache.split(",") if not Path(f).is_file()]
    if missing:
        parser.error(f"no such cache: {', '.join(missing)}")
    if not 1 <= args.jpeg_quality <= 100:
        parser.error(f"--jpeg-quality must be in 1..100, got {args.jpeg_quality}")
    from ..training.teacher import pack_cache

    out = pack_cache(args.cache, args.out, args.jpeg_quality, args.descriptors)
    print(f"packed {args.cache} into {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0
