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
import math
import os
import signal
import sys
import threading
from pathlib import Path

import yaml

EXIT_SKIPPED, EXIT_ERROR = 1, 2

EXTRACTOR_OPTIONS = (  # (flag, ExtractorSettings field, type, help)
    ("--variant", "variant", str, "CLIDD variant (A48, N64, ...; default A48)"),
    ("--weights", "weights", str, "'' = shipped weights (default), 'random', or a .pt/.pth path"),
    ("--device", "device", str, "auto (default), cpu, cuda or cuda:N"),
    ("--backend", "backend", str, "auto (default), torch, triton, onnxruntime or openvino"),
    ("--max-keypoints", "max_keypoints", int, "most keypoints per image (default 1024)"),
    ("--nms-radius", "nms_radius", int, "NMS radius in network pixels (default 2)"),
    ("--score-threshold", "score_threshold", float, "minimum detection logit (default none)"),
    ("--max-image-size", "max_image_size", int, "longer side the network runs at; 0 = input"),
)
MATCH_OPTIONS = (
    ("--method", "method", str, "auto (default: the variant's measured settings, see "
     "config/matcher.yaml), dual_softmax or mnn"),
    ("--temperature", "temperature", float, "dual-softmax temperature (default 20)"),
    ("--threshold", "threshold", float, "dual_softmax: min probability; mnn: min similarity"),
    ("--ratio", "ratio", float, "mnn only: Lowe ratio, 0 disables (default 0)"),
)


class CliError(Exception):
    """A bad option combination, reported like a bag error."""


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


def _add_process(sub) -> None:
    p = sub.add_parser("process", help="add features and matches topics to bags",
                       description="Run the extractor and the sequential matcher over every "
                       "image of a bag and write a bag of all input messages plus T/features "
                       "and T/matches (sensor_msgs/PointCloud2) per image topic T. Same "
                       "per-frame code as the nodes. Reads MCAP (plain, zstd, lz4) and sqlite3 "
                       "bags, metadata versions up to 9. `process INPUT_BAG OUTPUT_BAG` writes "
                       "one bag; `process IN... --out DIR` one bag per input under DIR (IN: "
                       "bag folders, .mcap / .db3 files, or folders searched for them), in "
                       "this process or on Ray workers, with a summary table and "
                       "DIR/summary.json. Exit status with --out: 0 every input done, 1 an "
                       "input failed or had frames skipped (listed at the end), 2 bad "
                       "arguments.")
    p.add_argument("inputs", nargs="+", metavar="IN",
                   help="INPUT_BAG OUTPUT_BAG, or with --out the inputs")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="folder for one output bag per input, named as the input")
    p.add_argument("--topic", action="append", default=None,
                   help="image topic to process (repeatable); default: every "
                   "sensor_msgs/Image and CompressedImage topic")
    p.add_argument("--params-file", help="a ROS 2 parameters YAML (as config/extractor.yaml, "
                   "config/matcher.yaml); the flags below override it")
    for flag, dest, kind, text in EXTRACTOR_OPTIONS + MATCH_OPTIONS:
        p.add_argument(flag, dest=dest, type=kind, default=None, help=text)
    p.add_argument("--descriptor-encoding", dest="descriptor_encoding", default=None,
                   help="float32 (default) or int8 descriptors in the features messages")
    p.add_argument("--vo", action="store_true",
                   help="also write T/odom (nav_msgs/Odometry): the vo node's front end on T's "
                   "matches with the CameraInfo beside T")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per process (default: torch's own; with --engine ray "
                   "the CPUs divided by the workers). Outputs are bit-identical between runs "
                   "at the same thread count")
    p.add_argument("--overwrite", action="store_true", help="replace outputs that exist")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    fleet = p.add_argument_group("several inputs (with --out)")
    fleet.add_argument("--engine", choices=("local", "ray"), default=None,
                       help="local: this process; ray: Ray workers (default when there are "
                       "several inputs and ray is installed, pip install '.[fleet]')")
    fleet.add_argument("--ray-address", default=None,
                       help="join this Ray cluster (default: $RAY_ADDRESS, else start a local "
                       "Ray instance for the run)")
    fleet.add_argument("--workers", type=int, default=None,
                       help="Ray workers, each loads the model once (default: one per CPU, "
                       "or per GPU on CUDA)")
    fleet.add_argument("--chunk-frames", type=int, default=None, metavar="K",
                       help="split bags of more than K image frames into ranges of K, "
                       "processed in parallel and written in order into one output, equal "
                       "to the unchunked one")
    fleet.add_argument("--resume", action="store_true",
                       help="skip inputs whose output is complete and was made from the same "
                       "input (sha256) with the same settings, weights and package version; "
                       "process the rest, replacing outdated outputs (the summary says why)")


def _add_record(sub) -> None:
    p = sub.add_parser("record", help="images, a video, or live topics -> bag",
                       description="Write a rosbag2 MCAP bag from a folder of images or a "
                       "video file (--images), or from live DDS topics (--topics).")
    p.add_argument("output_bag")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--images", metavar="DIR_OR_VIDEO",
                        help="folder of images (file-name order) or a video file")
    source.add_argument("--topics", nargs="+", metavar="TOPIC",
                        help="live topics to record until Ctrl-C, --duration or --idle-timeout")
    p.add_argument("--topic", default=None, help="image topic in the bag (default "
                   "/camera/image_raw, or /camera/image_raw/compressed with --compressed)")
    p.add_argument("--encoding", default="auto",
                   help="auto (mono8/mono16 for gray, rgb8 for colour), mono8, rgb8, bgr8, "
                   "mono16")
    p.add_argument("--compressed", choices=("jpeg", "png"), default=None,
                   help="write sensor_msgs/CompressedImage in this codec instead of raw Image")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--rate", type=float, default=None,
                   help="frames per second (default: the camera YAML's rate_hz, the video's "
                   "FPS, else 10)")
    p.add_argument("--stamps", choices=("rate", "filenames"), default="rate",
                   help="header stamps from the rate, or file names read as seconds (TUM)")
    p.add_argument("--start-time", type=float, default=None,
                   help="stamp of the first frame in seconds (default: now)")
    p.add_argument("--frame-id", default="camera")
    p.add_argument("--camera-info", metavar="YAML",
                   help="camera YAML (width/height/fx/fy/cx/cy/distortion, or ROS "
                   "camera_calibration format): adds CameraInfo beside the images")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="--topics: stop after S s")
    p.add_argument("--idle-timeout", type=float, default=None,
                   help="--topics: stop S s after the last message")
    p.add_argument("--discovery-timeout", type=float, default=30.0,
                   help="--topics: wait this long for publishers (default 30 s)")
    p.add_argument("--overwrite", action="store_true", help="replace OUTPUT_BAG if it exists")


def _add_play(sub) -> None:
    p = sub.add_parser("play", help="publish a bag's topics with recorded timing",
                       description="Publish every (or the chosen) topic of BAG over DDS with "
                       "the recorded message spacing; images with sensor-data QoS.")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start again at the end until Ctrl-C")
    p.add_argument("--topics", nargs="+", default=None, help="only these topics")
    p.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                   help="publish topic FROM as TO (repeatable)")
    p.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS until every image topic has a subscriber "
                        "(matched with our writer)")
    p.add_argument("--start-delay", type=float, default=0.5,
                   help="seconds between that and the first message (default 0.5): the "
                        "subscriber makes its own end of the match, under load seconds "
                        "later, and misses what comes before; raise it for short bags")


def _add_info(sub) -> None:
    p = sub.add_parser("info", help="topics, types, counts, duration, image formats",
                       description="Print a bag's topics, types, message counts, rates, "
                       "duration, and the size and encoding of each image topic.")
    p.add_argument("bag")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _add_generate(sub) -> None:
    from .fixtures import FIXTURES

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
    for add in (_add_record, _add_process, _add_play, _add_info, _add_recover,
                _add_generate):
        add(sub)
    return parser


def _params_file(path: str) -> dict:
    """Parameter values from a ROS 2 params YAML: the ros__parameters of every node entry."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise CliError(f"--params-file {path}: cannot read it ({exc})") from exc
    if not isinstance(data, dict):
        raise CliError(f"--params-file {path}: expected a mapping of node names")
    values = {}
    for entry in data.values():
        if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
            values.update(entry["ros__parameters"])
    if not values:
        raise CliError(f"--params-file {path}: no '<node>: ros__parameters:' section")
    return values


def _settings(args):
    from ..pipeline import DESCRIPTOR_ENCODINGS, ExtractorSettings, MatchSettings

    values = _params_file(args.params_file) if args.params_file else {}
    for _, dest, _, _ in EXTRACTOR_OPTIONS + MATCH_OPTIONS:
        if getattr(args, dest) is not None:
            values[dest] = getattr(args, dest)
    if values.get("score_threshold") is not None and not math.isfinite(
            float(values["score_threshold"])):
        values["score_threshold"] = float("-inf")
    encoding = args.descriptor_encoding or values.get("descriptor_encoding", "float32")
    if encoding not in DESCRIPTOR_ENCODINGS:
        raise CliError(f"--descriptor-encoding {encoding!r}: expected one of "
                       f"{', '.join(DESCRIPTOR_ENCODINGS)}")
    extractor = ExtractorSettings.from_mapping(values)
    matching = MatchSettings().updated(values)
    for problem in (extractor.problem(), matching.problem()):
        if problem:
            raise CliError(problem)
    return extractor, matching, encoding


FLEET_ONLY = ("engine", "ray_address", "workers", "chunk_frames", "resume")


def _run_process(args, stop) -> int:
    extractor, matching, encoding = _settings(args)
    if args.threads is not None and args.threads < 1:
        raise CliError(f"--threads must be >= 1, got {args.threads}")
    vo = None
    if args.vo:
        from ..vo import VOSettings

        vo = VOSettings()
    if args.out is not None:
        return _run_fleet(args, stop, extractor, matching, encoding, vo)
    given = [f"--{name.replace('_', '-')}" for name in FLEET_ONLY if getattr(args, name)]
    if given or len(args.inputs) != 2:
        raise CliError(f"{' '.join(given) or f'{len(args.inputs)} paths'}: give INPUT_BAG "
                       "OUTPUT_BAG, or the inputs and --out DIR")
    from .bag_process import process_bag

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    summary = process_bag(args.inputs[0], args.inputs[1], args.topic, extractor, matching,
                          encoding, overwrite=args.overwrite, progress=not args.no_progress,
                          stop=stop, vo=vo)
    print("\n".join(summary.lines()))
    if summary.interrupted:
        return 128 + (stop.signum or 2)
    return EXIT_SKIPPED if summary.skipped else 0


def _run_fleet(args, stop, extractor, matching, encoding, vo) -> int:
    from .bag_fleet import (
        FleetError,
        FleetSettings,
        check_options,
        find_inputs,
        ray_available,
        run_fleet,
    )

    out = Path(args.out)
    try:
        jobs, hidden = find_inputs(args.inputs, out)
        check_options(jobs, extractor, vo, args.chunk_frames, args.workers, args.overwrite,
                      args.resume)
        engine = args.engine or ("ray" if len(jobs) > 1 and ray_available() else "local")
        if engine == "local" and args.workers not in (None, 1):
            raise FleetError("--workers needs --engine ray (the local engine is this process)")
        if hidden:
            print(f"passed over {len(hidden)} hidden folders (e.g. {hidden[0]}: a killed "
                  "run's partial output); name them to process them")
        settings = FleetSettings(extractor, matching, encoding,
                                 tuple(args.topic) if args.topic else None, vo, args.threads)
        summary = run_fleet(jobs, out, settings, engine, args.workers, args.ray_address,
                            args.chunk_frames, args.resume, not args.no_progress, stop)
    except FleetError as exc:
        raise CliError(str(exc)) from exc
    print("\n".join(summary.lines()))
    if summary.interrupted:
        return 128 + (stop.signum or 2)
    return EXIT_SKIPPED if summary.problems else 0


def _run_record(args, stop) -> int:
    if args.topics:
        from .bag_ros import record_topics

        counts = record_topics(args.output_bag, args.topics, args.duration, args.idle_timeout,
                               args.discovery_timeout, args.overwrite, stop=stop)
    else:
        from .bag_record import RecordOptions, record_images

        topic = args.topic or ("/camera/image_raw/compressed" if args.compressed
                               else "/camera/image_raw")
        options = RecordOptions(topic=topic, encoding=args.encoding, compressed=args.compressed,
                                jpeg_quality=args.jpeg_quality, rate_hz=args.rate,
                                stamps=args.stamps, start_time_s=args.start_time,
                                frame_id=args.frame_id, camera_info=args.camera_info,
                                max_frames=args.max_frames)
        counts = record_images(args.images, args.output_bag, options, args.overwrite)
    print(f"wrote {args.output_bag}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 128 + stop.signum if stop() else 0


def _run_play(args, stop) -> int:
    from .bag_ros import play

    counts = play(args.bag, args.rate, args.loop, args.topics, args.remap,
                  args.wait_for_subscribers, args.start_delay, stop=stop)
    print("published " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0


def _run_info(args, stop) -> int:
    import json

    from .bag_info import bag_info, format_info

    info = bag_info(args.bag)
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def _run_recover(args, stop) -> int:
    from ..bagio import recover

    print("\n".join(recover(args.path, args.output, args.overwrite, args.keep_partial).lines()))
    return 0


def _run_generate(args, stop) -> int:
    from .fixtures import generate

    generate(args.name, args.output_bag, args.frames, args.rate, args.width, args.height,
             args.overwrite)
    print(f"wrote {args.output_bag}")
    return 0


COMMANDS = {"process": _run_process, "record": _run_record, "play": _run_play,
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
    # ValueError: settings the extractor refuses; RuntimeError: WeightsError (missing or
    # corrupt weights) and device=cuda without CUDA.
    except (BagError, CliError, ValueError, RuntimeError) as exc:
        print(f"clidd-bag {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
