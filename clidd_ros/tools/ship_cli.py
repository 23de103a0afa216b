"""`clidd-train ship` and `clidd-train record`: the shipping rule (training/shipping.py).

  clidd-train ship --variant V --candidate RUN/V.pt --real-pose POSE.json
      [--real-homography EVD.json] [--cycles CYCLES.json] [--metrics VAL.json]
      [--force --reason TEXT]
  clidd-train record --real-pose POSE.json [...] [--real-homography ...] [--metrics ...]
      [--matchers MATCHERS.json] [V ...]

`ship` exits 0 when the candidate replaced the shipped file, 1 when the rule refused it
(nothing on disk changes; the table says why), 2 when it cannot be judged (a missing file
or result row).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..model.config import VARIANTS
from ..model.weights import WEIGHTS_DIR


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--real-homography", type=Path, action="append", default=[],
                        help="clidd-eval homography results (EVD pairs)")
    parser.add_argument("--metrics", type=Path, action="append", default=[],
                        help="clidd-eval synthetic validation results (rows matched on the "
                             "weights' sha256)")
    parser.add_argument("--keypoints", choices=("subpixel", "integer"), default="subpixel",
                        help="read the rows of this keypoint mode (default: %(default)s, the "
                             "extractor's)")
    parser.add_argument("--draws", type=int, default=2000,
                        help="bootstrap draws (default: %(default)s)")
    parser.add_argument("--weights-dir", type=Path, default=WEIGHTS_DIR,
                        help="the shipped files and manifest.json (default: the package's)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    ship = commands.add_parser("ship", help="replace a shipped file if the rule allows")
    ship.add_argument("--variant", required=True, choices=list(VARIANTS))
    ship.add_argument("--candidate", required=True, type=Path,
                      help="the VARIANT.pt of a clidd-train run folder")
    ship.add_argument("--real-pose", required=True, type=Path,
                      help="clidd-eval pose results holding rows of the shipped file and of "
                           "the candidate, measured in one call")
    ship.add_argument("--cycles", type=Path, default=None,
                      help="clidd-eval cycles results holding rows of both files: refuse a "
                           "candidate whose median rotation cycle error rises beyond the "
                           "noise on any sequence (sequences that chose no file)")
    ship.add_argument("--force", action="store_true",
                      help="ship although the rule refuses (needs --reason)")
    ship.add_argument("--reason", default=None, help="why, recorded in the manifest")
    _common(ship)
    record = commands.add_parser("record", help="record the metrics of the shipped files")
    record.add_argument("variants", nargs="*", default=list(VARIANTS))
    record.add_argument("--table", type=Path, default=None,
                        help="also write the shipped files' figures as a markdown table")
    record.add_argument("--real-pose", type=Path, action="append", default=[],
                        help="clidd-eval pose results; every file of a variant they measured "
                             "counts as a candidate tried on these pairs")
    record.add_argument("--matchers", type=Path, action="append", default=[],
                        help="clidd-eval pose --matchers results: each variant's matcher "
                             "settings (method: auto) chosen from the rows of its shipped file")
    _common(record)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ..training.shipping import (
        ShipError,
        ShipRule,
        judge,
        load_manifest,
        record_shipped,
        ship,
        shipped_table,
    )

    parser = build_parser()
    args = parser.parse_args(argv)
    rule = ShipRule(draws=args.draws, keypoints=args.keypoints)
    try:
        if args.command == "record":
            for line in record_shipped(args.weights_dir, args.variants, args.real_pose,
                                       args.real_homography, args.metrics, rule,
                                       args.matchers):
                print(line)
            if args.table is not None:
                args.table.parent.mkdir(parents=True, exist_ok=True)
                args.table.write_text(shipped_table(load_manifest(args.weights_dir)))
            return 0
        if args.force and not args.reason:
            parser.error("--force needs --reason TEXT (recorded in the manifest)")
        if len(args.real_homography) > 1:
            parser.error("ship takes one --real-homography file")
        homography = args.real_homography[0] if args.real_homography else None
        verdict = judge(args.variant, args.candidate, args.real_pose, homography,
                        args.weights_dir, rule, args.cycles)
        print(verdict.table())
        if not verdict.ships and not args.force:
            print(f"clidd-train ship: {args.variant} not shipped; the shipped file and the "
                  "manifest are unchanged", file=sys.stderr)
            return 1
        entry = ship(verdict, args.candidate, args.weights_dir, homography, args.metrics,
                     args.reason if args.force else None, rule)
    except ShipError as exc:
        print(f"clidd-train {args.command}: {exc}", file=sys.stderr)
        return 2
    forced = " (forced: the rule refused it)" if not verdict.ships else ""
    print(f"shipped {args.variant}: {entry['sha256'][:12]}{forced}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
