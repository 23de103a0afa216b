"""`clidd-bag process`: one bag (:mod:`clidd_ros.bagtools.process`) or many
(:mod:`clidd_ros.fleet`)."""
from __future__ import annotations

from pathlib import Path

EXIT_SKIPPED = 1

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



def add_process_parser(sub) -> None:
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


FLEET_ONLY = ("engine", "ray_address", "workers", "chunk_frames", "resume")


def run_process(args, stop) -> int:
    from ..bagtools.process import process_bag  # torch: after main's configure_openmp
    from ..bagtools.settings import process_settings

    flags = {dest: getattr(args, dest) for _, dest, _, _ in EXTRACTOR_OPTIONS + MATCH_OPTIONS}
    extractor, matching, encoding = process_settings(flags, args.params_file,
                                                     args.descriptor_encoding)
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    vo = None
    if args.vo:
        from ..vo import VOSettings

        vo = VOSettings()
    if args.out is not None:
        return _run_fleet(args, stop, extractor, matching, encoding, vo)
    given = [f"--{name.replace('_', '-')}" for name in FLEET_ONLY if getattr(args, name)]
    if given or len(args.inputs) != 2:
        raise ValueError(f"{' '.join(given) or f'{len(args.inputs)} paths'}: give INPUT_BAG "
                         "OUTPUT_BAG, or the inputs and --out DIR")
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
    from ..fleet import (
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
        raise ValueError(str(exc)) from exc
    print("\n".join(summary.lines()))
    if summary.interrupted:
        return 128 + (stop.signum or 2)
    return EXIT_SKIPPED if summary.problems else 0
