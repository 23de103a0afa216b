"""`clidd-eval`: accuracy of CLIDD variants side by side with ORB, SIFT and ALIKED.

  clidd-eval pose --root ../shared/data/realval/pose [methods]
      relative pose on real calibrated scenes: AUC@5/10/20 overall and per scene
  clidd-eval homography --root ../shared/data/realval/homography [methods]
      real planar pairs (1.*, 2.*, H.txt or HPatches sequences): MHA@1/3/5/10
  clidd-eval --images DIR [methods]
      synthetic homographies of single photos (MHA@1/3/5, precision@3px, inliers)
  clidd-eval cycles --root ../shared/data/sequences [methods]
      image sequences without ground truth: rotation cycle error of frame triplets
  clidd-eval vo ...   (visual-odometry front-end evaluation, see `clidd-eval vo --help`)

methods: --variant V (repeatable, or 'all') [--weights FILE per variant]
         [--keypoints subpixel|integer|both]
         [--baselines ORB,SIFT,aliked-t16,aliked-n16,aliked-n32] [--matcher mnn|dual_softmax]

Exit status: 0 done; 2 bad arguments or unreadable input.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..evaluation.cycles import MAX_SPAN
from ..evaluation.matchers import DEFAULT_SPECS
from ..evaluation.methods import MATCHERS
from ..evaluation.runs import (
    BASELINES,
    KEYPOINT_MODES,
    run_cycles,
    run_homography,
    run_pose,
    run_real_homography,
)
from ..model.config import VARIANTS


def _add_method_arguments(parser: argparse.ArgumentParser, keypoints: int) -> None:
    parser.add_argument("--variant", action="append", default=None,
                        help=f"CLIDD variant(s) to evaluate ({', '.join(VARIANTS)} or 'all'); "
                             "repeat the flag for several")
    parser.add_argument("--weights", action="append", default=None,
                        help="weights file(s), one per --variant (default: shipped)")
    parser.add_argument("--baselines", default="",
                        help=f"comma-separated rows among {', '.join(BASELINES)}")
    parser.add_argument("--keypoints", choices=KEYPOINT_MODES, default="subpixel",
                        help="CLIDD keypoint positions: sub-pixel refined (the extractor's "
                             "default), integer pixels (rows named '... integer'), or a row "
                             "of each (default: %(default)s)")
    parser.add_argument("--subpixel", dest="keypoints", action="store_const", const="both",
                        help="the same as --keypoints both (the flag of the results recorded "
                             "until 2026-12-22, when integer keypoints were the default)")
    parser.add_argument("--max-keypoints", type=int, default=keypoints,
                        help="keypoints per image (default: %(default)s)")
    parser.add_argument("--max-image-size", type=int, default=None,
                        help="CLIDD rows: the extractor's max_image_size (network input "
                             "resized down to this longer side; keypoints in image pixels)")
    parser.add_argument("--matcher", choices=MATCHERS, default="mnn",
                        help="matcher for float descriptors (ORB: always MNN on Hamming "
                             "distances; default: %(default)s)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: torch's choice); the FPS column is "
                             "measured with it")
    parser.add_argument("--out", type=Path, default=None,
                        help="write results.json, results.csv (and plots) here")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", required=True, type=Path, help="folder of photographs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="use only the first N images")
    _add_method_arguments(parser, 1024)
    return parser


def _real_data_parser(command: str, description: str, root: str) -> argparse.ArgumentParser:
    """The parser of a subcommand over real data under ``--root`` (``root``: its help)."""
    parser = argparse.ArgumentParser(prog=f"clidd-eval {command}", description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", required=True, type=Path, help=root)
    return parser


def build_pose_parser() -> argparse.ArgumentParser:
    parser = _real_data_parser(
        "pose", "Relative-pose AUC on real calibrated scenes (see clidd_ros/evaluation/pose.py "
        "for the protocol).", "a scene folder (images/, cameras.txt, pairs.txt) or a folder "
        "of them")
    parser.add_argument("--threshold-px", type=float, default=1.0,
                        help="essential-matrix RANSAC threshold in pixels (divided by the mean "
                             "focal length; default: %(default)s)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (on stderr, one step per pair and method)")
    parser.add_argument("--plot", action="store_true",
                        help="with --out: auc_vs_fps.png (AUC@10 against extraction FPS)")
    parser.add_argument("--matchers", default=None, metavar="SPEC,SPEC,...",
                        help="CLIDD rows: match every pair with each of these settings "
                             "(METHOD[:NAME=VALUE...], e.g. mnn:ratio=0.95 or "
                             "dual_softmax:temperature=10), each image detected once; 'grid' = "
                             f"{','.join(DEFAULT_SPECS)}. One row per setting, named "
                             "'METHOD [SPEC]', for clidd-train record --matchers")
    _add_method_arguments(parser, 2048)
    return parser


def build_real_homography_parser() -> argparse.ArgumentParser:
    parser = _real_data_parser(
        "homography", "MHA@1/3/5/10 on real planar pairs: folders of 1.*, 2.*, H.txt "
        "(x2 ~ H x1) or HPatches sequences (1.ppm .. 6.ppm, H_1_k).", "folder of pair folders")
    _add_method_arguments(parser, 2048)
    return parser


def build_cycles_parser() -> argparse.ArgumentParser:
    parser = _real_data_parser(
        "cycles", "Rotation cycle consistency on real image sequences without ground truth: "
        "for frames i < j < l the estimated rotations must compose (R_il = R_jl R_ij); the "
        "angle they miss by, per triplet (see clidd_ros/evaluation/cycles.py).",
        "a sequence folder (images and intrinsics.yaml) or a folder of them")
    parser.add_argument("--max-span", type=int, default=MAX_SPAN,
                        help="triplets span at most this many frames (default: %(default)s)")
    parser.add_argument("--threshold-px", type=float, default=1.0,
                        help="essential-matrix RANSAC threshold in pixels (default: "
                             "%(default)s)")
    _add_method_arguments(parser, 2048)
    return parser


SUBCOMMANDS = {"pose": (build_pose_parser, run_pose),
               "homography": (build_real_homography_parser, run_real_homography),
               "cycles": (build_cycles_parser, run_cycles)}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "vo":
        from .eval_vo import main as vo_main

        return vo_main(argv[1:])
    if argv and argv[0] in SUBCOMMANDS:
        make_parser, run = SUBCOMMANDS[argv[0]]
        args = make_parser().parse_args(argv[1:])
    else:
        args, run = build_parser().parse_args(argv), run_homography
    try:
        return run(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"clidd-eval: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
