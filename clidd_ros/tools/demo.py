"""`make demo`: a bag replayed over DDS into the extractor and matcher nodes, live.

What it starts, prints and writes: :mod:`clidd_ros.rosio.demo`. Exit status: 0 when frames
came out, 1 when none did, 2 for a setup problem (missing shipped weights, bad bag).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..bagtools.fixtures import MONO_TOPIC
from ..rosio.demo import DEFAULT_BAG, run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--bag", type=Path, default=DEFAULT_BAG,
                        help=f"rosbag2 folder to replay (default {DEFAULT_BAG})")
    parser.add_argument("--topic", default=MONO_TOPIC, help="image topic of the bag")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default demo_output/<date-time>)")
    parser.add_argument("--rate", type=float, default=1.0, help="replay speed factor")
    parser.add_argument("--weights", default="",
                        help="extractor weights; empty (default) = the shipped A48 weights. "
                        "'random' exists for the demo's own tests only")
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
