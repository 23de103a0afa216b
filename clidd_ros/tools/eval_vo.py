"""`clidd-eval vo`: the monocular VO front end fed by each feature method, and with ``--stereo``
the stereo VO on a rendered stereo bag (the evaluation: :mod:`clidd_ros.evaluation.vo`).

* Bags with ground truth (geometry_msgs/PoseStamped world-from-camera, as bags/textured_room):
  per-pair rotation error and translation-direction error (median, 90th percentile), failures,
  inliers; a trajectory plot (PNG, top view, step lengths from the ground truth).
* Image sequences without ground truth (../shared/data/sequences/*: images + intrinsics.yaml):
  inliers, inlier ratio, failures.
* ``--stereo``: rig bags (bags/stereo_room) through the nodes' own objects: the same errors
  plus each step's length error in % of the true length, with the monocular VO beside it.

  clidd-eval vo [--bag bags/textured_room] [--sequences DIR] [--methods A48,M64,U128,ORB]
                [--weights random] [--max-keypoints 1024] [--out DIR]
  clidd-eval vo --stereo [--bag bags/stereo_room] [--left cam0 --right cam1] [--methods A48]

Exit status: 0 done; 2 bad arguments or unreadable input.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..bagio import BagError
from ..evaluation.vo import (
    DEFAULT_BAG,
    DEFAULT_METHODS,
    DEFAULT_SEQUENCES,
    DEFAULT_STEREO_BAG,
    DEFAULT_STEREO_METHODS,
    REPO,
    format_table,
    run,
)
from ..model.weights import WeightsError
from ..vo import VOSettings


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-eval vo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bag", action="append", type=Path, default=None,
                        help=f"bag(s) to evaluate (default {DEFAULT_BAG.relative_to(REPO)}); "
                             "ground truth from its PoseStamped topic when present")
    parser.add_argument("--image-topic", default=None,
                        help="image topic of the bag(s) (default: the first sensor_msgs/Image)")
    parser.add_argument("--sequences", type=Path, default=DEFAULT_SEQUENCES,
                        help="folder of image sequences, each with intrinsics.yaml (default "
                             "../shared/data/sequences; skipped when absent)")
    parser.add_argument("--no-sequences", action="store_true", help="bags only")
    parser.add_argument("--methods", default=None,
                        help="comma-separated rows: CLIDD variants and/or ORB, SIFT "
                             f"(default {','.join(DEFAULT_METHODS)}; with --stereo CLIDD "
                             f"variants only, default {','.join(DEFAULT_STEREO_METHODS)})")
    parser.add_argument("--stereo", action="store_true",
                        help="stereo VO on rig bags (default "
                             f"{DEFAULT_STEREO_BAG.relative_to(REPO)}): the nodes' extraction "
                             "and matching, metric steps, step-length error; the monocular "
                             "VO on the same matches beside it")
    parser.add_argument("--left", default="cam0", help="--stereo: the left camera's name")
    parser.add_argument("--right", default="cam1", help="--stereo: the right camera's name")
    parser.add_argument("--weights", default=None,
                        help="weights for every CLIDD row: a file or 'random' (default: shipped)")
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--max-frames", type=int, default=None, help="first N frames only")
    parser.add_argument("--threshold-px", type=float, default=VOSettings.threshold_px,
                        help="USAC_MAGSAC threshold in pixels")
    parser.add_argument("--ransac-trials", type=int, default=1,
                        help="monocular rows: run the VO this many times over the same "
                             "matches in other orders and pool the errors (default: "
                             "%(default)s)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (on stderr, one step per frame and method)")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "vo_eval",
                        help="results.json and <bag>_trajectory.png go here")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rows, notes = run(args)
    except (BagError, WeightsError, ValueError, OSError) as exc:
        print(f"clidd-eval vo: {exc}", file=sys.stderr)
        return 2
    if args.stereo:
        print(f"stereo VO: rig extraction ({args.max_keypoints} keypoints, sub-pixel), "
              "dual-softmax matches (left sequential, left:right), PnP on the triangulated "
              f"stereo points (USAC threshold {args.threshold_px} px); the monocular VO on the "
              "same sequential matches beside it; errors in degrees, step length in % of the "
              "true one")
    else:
        print(f"monocular VO front end: MNN matches, USAC_MAGSAC essential matrix "
              f"({args.threshold_px} px), recoverPose, Sampson refinement; "
              f"{args.max_keypoints} keypoints; errors in degrees")
    print("\n".join(format_table(rows)))
    for note in notes:
        print(f"note: {note}")
    return 0
