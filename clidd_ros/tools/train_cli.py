"""`clidd-train`: distil a CLIDD variant from ALIKED-N32 on a folder of photographs.

`clidd-train ship ...` and `clidd-train record ...` apply the shipping rule (see
``clidd-train ship --help``); `clidd-train losses ...` compares files' losses on training and
held-out photographs; `clidd-train pack ...` packs teacher caches for another machine."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..model.config import VARIANTS
from ..training.data import HomographyRanges

DEFAULT_TEACHER = (Path(__file__).resolve().parents[2].parent
                   / "shared/weights/teacher/aliked-n32.pth")


def _scale_range(text: str) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (two numbers), got {text!r}") from None
    if not 0 < low <= high:
        raise argparse.ArgumentTypeError(f"need 0 < LO <= HI, got {text!r}")
    return low, high


def _loss_weights(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected DS,OP,US (three numbers >= 0), got {text!r}")
    return values


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-train", description=__doc__)
    parser.add_argument("--variant", required=True, choices=list(VARIANTS))
    parser.add_argument("--images", type=Path, default=None,
                        help="training photographs (never the validation folder); a --cache "
                             "is checked against them; needed to build a missing cache")
    parser.add_argument("--out", required=True, type=Path, help="run folder (checkpoint, log)")
    parser.add_argument("--teacher", type=Path, default=DEFAULT_TEACHER,
                        help="ALIKED-N32 weights (default: %(default)s)")
    parser.add_argument("--cache", default=None,
                        help="teacher cache .npz, or several joined with commas "
                             "(default: OUT/../teacher_cache_<size>.npz, built when missing)")
    parser.add_argument("--crop-size", type=int, default=256)
    parser.add_argument("--crops-per-image", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    parser.add_argument("--leg-minutes", type=float, default=None,
                        help="stop this call after so many minutes (checkpoint and export) "
                             "without changing the schedule; --resume goes on")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--keypoints", type=int, default=1024,
                        help="teacher keypoints used per crop (the paper: 1024)")
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--schedule", choices=("cosine", "step"), default="cosine",
                        help="lr schedule: cosine decay to 1 %% of --lr, or the paper's halving "
                             "per third of the budget (default: %(default)s)")
    parser.add_argument("--loss-weights", type=_loss_weights, default=None,
                        help="w_DS,w_OP,w_US instead of the paper's table for the variant")
    parser.add_argument("--warmup", type=int, default=100,
                        help="iterations of linear lr warm-up (default: %(default)s)")
    ranges = HomographyRanges()
    parser.add_argument("--rotation", type=float, default=ranges.max_rotation_deg,
                        help="max in-plane rotation of the training homographies, degrees "
                             "(default: %(default)s)")
    parser.add_argument("--scale", type=_scale_range, default=ranges.scale,
                        help="LO,HI scale range of the training homographies, log-uniform "
                             "(default: %(default)s)")
    parser.add_argument("--perspective", type=float, default=ranges.max_perspective,
                        help="max |h31|, |h32| of the training homographies, 1/px "
                             "(default: %(default)s)")
    parser.add_argument("--parallax-cache", default=None,
                        help="rendered 3D pairs with parallax and occlusion (.npz, several "
                             "joined with commas; one file is built from --images when "
                             "missing, --parallax-pairs pairs at --crop-size)")
    parser.add_argument("--parallax-pairs", type=int, default=444,
                        help="pairs rendered when --parallax-cache is built (default: "
                             "%(default)s)")
    parser.add_argument("--parallax-fraction", type=float, default=0.5,
                        help="share of the samples taken from --parallax-cache (default: "
                             "%(default)s)")
    parser.add_argument("--detection-target", choices=("nearest", "bilinear"),
                        default="nearest",
                        help="detection loss target: the teacher keypoint rounded to a pixel "
                             "(the paper), or split bilinearly over its four pixels so the "
                             "sub-pixel refinement learns its position (default: "
                             "%(default)s)")
    parser.add_argument("--distil-from", default=None, metavar="VARIANT[=FILE]",
                        help="also learn the similarity matrices of this trained CLIDD "
                             "network (its shipped file, or FILE): KL of their row and "
                             "column softmaxes; descriptor sizes may differ")
    parser.add_argument("--distil-weight", type=float, default=1.0,
                        help="weight of that term (default: %(default)s)")
    parser.add_argument("--average-decay", type=float, default=0.0, metavar="DECAY",
                        help="also keep an exponential moving average of the weights, "
                             "started from the first ones (--init's file), and export it as "
                             "OUT/VARIANT.pt, the last step's as OUT/VARIANT_last.pt; e.g. "
                             "0.999 (default: off)")
    parser.add_argument("--device", default="cpu",
                        help="where the network trains: cpu, cuda[:N] or auto (cuda when "
                             "available); batches are built on the CPU (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=2,
                        help="torch CPU threads (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--init", type=Path, default=None,
                        help="start from these weights (an exported or shipped VARIANT.pt) "
                             "with a new lr schedule: fine-tuning, usually with a lower --lr")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("ship", "record"):
        from .ship_cli import main as ship_main

        return ship_main(argv)
    if argv and argv[0] == "pack":
        from .pack_cli import main as pack_main

        return pack_main(argv[1:])
    if argv and argv[0] == "losses":
        from .losses_cli import main as losses_main

        return losses_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.init is not None and args.resume:
        parser.error("--init starts a new run and --resume continues one: give one of them")
    if args.init is not None and not args.init.is_file():
        parser.error(f"--init: no such file: {args.init}")
    try:
        from ..model.weights import WeightsError
        from ..training.teacher import CacheMismatch, build_missing_caches
        from ..training.trainer import TrainConfig, train
    except ImportError as exc:
        print(f"clidd-train needs the 'train' extra (kornia): {exc}", file=sys.stderr)
        return 2
    if not 0.0 < args.parallax_fraction <= 1.0:
        parser.error(f"--parallax-fraction must be in (0, 1], got {args.parallax_fraction}")
    if args.distil_from is not None:
        variant, _, path = args.distil_from.partition("=")
        if variant not in VARIANTS:
            parser.error(f"--distil-from: unknown variant {variant!r} (one of "
                         f"{', '.join(VARIANTS)})")
        if path and not Path(path).is_file():
            parser.error(f"--distil-from: no such file: {path}")
    if args.average_decay != 0:
        from ..training.averaging import check_decay
        try:
            check_decay(args.average_decay)
        except ValueError as exc:
            parser.error(f"--average-decay (0 for none): {exc}")
    if args.distil_weight < 0:
        parser.error(f"--distil-weight must be >= 0, got {args.distil_weight}")
    from ..extractor import resolve_device
    try:
        resolve_device(args.device)
    except (RuntimeError, ValueError) as exc:
        parser.error(f"--device: {exc}")
    cache = args.cache or str(args.out.parent / f"teacher_cache_{args.crop_size}.npz")
    try:
        build_missing_caches(args.images, args.teacher, cache, args.parallax_cache,
                             args.crop_size, args.crops_per_image, args.parallax_pairs,
                             args.seed)
    except FileNotFoundError as exc:
        print(f"clidd-train: {exc}", file=sys.stderr)
        return 2
    cfg = TrainConfig(variant=args.variant, cache=str(cache), out=str(args.out),
                      images=str(args.images) if args.images else None,
                      leg_minutes=args.leg_minutes,
                      iterations=args.iterations, minutes=args.minutes,
                      batch_size=args.batch_size, max_keypoints=args.keypoints, lr=args.lr,
                      threads=args.threads, seed=args.seed, schedule=args.schedule,
                      warmup_iterations=args.warmup, weights_override=args.loss_weights,
                      parallax_cache=args.parallax_cache,
                      parallax_fraction=args.parallax_fraction,
                      detection_target=args.detection_target, device=args.device,
                      distil_from=args.distil_from, distil_weight=args.distil_weight,
                      average_decay=args.average_decay,
                      homography=HomographyRanges(max_rotation_deg=args.rotation,
                                                  scale=args.scale,
                                                  max_perspective=args.perspective))
    try:
        exported = train(cfg, resume=args.resume, init=args.init)
    except (WeightsError, CacheMismatch) as exc:
        print(f"clidd-train: {exc}", file=sys.stderr)
        return 2
    print(f"weights written to {exported}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
