"""`clidd-bag`: record, process, play, inspect and recover rosbag2 bags; make fixture bags.

Exit status: 0 success; 1 `process` finished but skipped malformed frames (with --out: or
an input failed, and the others were done); 2 an error (a missing, truncated or corrupt bag,
bad metadata, an unknown topic or type, a bad option: the message names it, and no output
bag is left behind); 128 + signal number (130 for
SIGINT, 143 for SIGTERM) when `process` or `record` was interrupted: the output bag is
closed, valid and holds everything processed so far. A recorder killed outright (SIGKILL,
the OOM killer, power loss) leaves the partial folder it names at start; `recover` makes it
a bag.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from .bag_process_cli import add_process_parser, run_process
from .bag_record_cli import add_play_parser, add_record_parser, run_play, run_record

EXIT_ERROR = 2


class StopFlag:
    """Set by SIGINT / SIGTERM, polled by the long-running commands between messages, so
    they stop at a clean point; remembers the signal for the exit status."""

    def __init__(self):
        self.event = threading.Event()
        self.signum: int | None = None

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._handle)

    def _handle(self, signum, _frame) -> None:
        self.signum = signum
        self.event.set()

    def __call__(self) -> bool:
        return self.event.is_set()


def _add_info(sub) -> None:
    p = sub.add_parser("info", help="topics, types, counts, duration, image formats",
                       description="Print a bag's topics, types, message counts, rates, "
                       "duration, and the size and encoding of each image topic.")
    p.add_argument("bag")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _add_generate(sub) -> None:
    from ..bagtools.fixtures import FIXTURES

    p = sub.add_parser("generate", help="render the fixture bags (bags/)",
                       description="Render a fixture bag with the exact ray-plane renderer: "
                       + "; ".join(f"{k}: {v[0]}" for k, v in FIXTURES.items()) + ".")
    p.add_argument("name", choices=sorted(FIXTURES))
    p.add_argument("output_bag")
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--rate", type=float, default=None)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--overwrite", action="store_true")


def _add_recover(sub) -> None:
    p = sub.add_parser("recover", help="make a bag of a killed recorder's partial data",
                       description="Read the MCAP of PATH (the hidden .NAME.partial-* folder a "
                       "killed `record` or `process` left, which `record` names at start; a "
                       "bag folder without metadata.yaml; or a .mcap file) up to its first "
                       "torn or unreadable record and write it as a bag with metadata.yaml, "
                       "as `ros2 bag reindex` does. The output defaults to NAME beside the "
                       "partial folder (which is then deleted), or to the bag folder itself.")
    p.add_argument("path")
    p.add_argument("--output", "-o", default=None,
                   help="the recovered bag (needed for a .mcap file, or a folder that "
                   "holds more than its .mcap)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the output bag if it exists")
    p.add_argument("--keep-partial", action="store_true",
                   help="keep the partial folder after recovering it")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-bag", description=__doc__.splitlines()[0],
                                     epilog=" ".join(__doc__.split("\n\n", 1)[1].split()))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (add_record_parser, add_process_parser, add_play_parser, _add_info, _add_recover,
                _add_generate):
        add(sub)
    return parser


def _run_info(args, stop) -> int:
    import json

    from ..bagtools.info import bag_info, format_info

    info = bag_info(args.bag)
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def _run_recover(args, stop) -> int:
    from ..bagio import recover

    print("\n".join(recover(args.path, args.output, args.overwrite, args.keep_partial).lines()))
    return 0


def _run_generate(args, stop) -> int:
    from ..bagtools.fixtures import generate

    generate(args.name, args.output_bag, args.frames, args.rate, args.width, args.height,
             args.overwrite)
    print(f"wrote {args.output_bag}")
    return 0


COMMANDS = {"process": run_process, "record": run_record, "play": run_play,
            "info": _run_info, "recover": _run_recover, "generate": _run_generate}


def main(argv: list[str] | None = None) -> int:
    from ..runtime import configure_openmp

    configure_openmp()  # before the commands import torch
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from ..bagio import BagError
    from ..runtime import tune_allocator

    tune_allocator()  # the offline commands run the Extractor frame after frame, as nodes do
    stop = StopFlag()
    stop.install()
    try:
        return COMMANDS[args.command](args, stop)
    except BrokenPipeError:  # output piped into e.g. `head`, which exited: not an error
        sys.stdout = open(os.devnull, "w")  # stays open until exit
        return 0
    # ValueError: bad options and settings the extractor refuses; RuntimeError: WeightsError
    # (missing or corrupt weights) and device=cuda without CUDA.
    except (BagError, ValueError, RuntimeError) as exc:
        print(f"clidd-bag {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
