"""`clidd-export onnx`: the deployment-form network as ONNX files for any runtime.

Writes ``PREFIX.dense.onnx`` (float RGB image -> logits + three feature levels + the top
``--keypoints`` after NMS of ``--nms-radius`` and the border), ``PREFIX.dense_gray.onnx`` (the
same for a gray image), ``PREFIX.dense_rgb8.onnx`` and ``PREFIX.dense_gray8.onnx`` (the same
for uint8 RGB and gray images),
``PREFIX.describe.onnx`` (levels + keypoints -> unit-norm descriptors) and ``PREFIX.json``
(what the inputs and outputs mean, what the dense graphs already do, the weights' sha256) into
``--out``; see :mod:`clidd_ros.engines.export` for the format.
Both graphs are checked with ``onnx.checker`` (``--no-check`` skips it, e.g. without onnx).
The network size is fixed at export (multiples of 32): export once per camera resolution, as
``Extractor`` does (it runs at the input size rounded down to multiples of 32, or at
``max_image_size``). The same files feed ONNX Runtime, OpenVINO and TensorRT's ``trtexec``.
Files of an earlier export with the same prefix are kept (exit 2) unless ``--overwrite``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clidd-export", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    onnx = sub.add_parser("onnx", help="dense part + description head as ONNX + a JSON sidecar",
                          description="Export one variant as two ONNX graphs and a JSON.")
    onnx.add_argument("--variant", default="A48", help="A48 ... U128 (default A48)")
    onnx.add_argument("--weights", default=None,
                      help="weights file (ours or an official release file), or 'random'; "
                           "default: the shipped weights of the variant")
    onnx.add_argument("--height", type=int, default=480,
                      help="network input height, a multiple of 32 (default 480)")
    onnx.add_argument("--width", type=int, default=640,
                      help="network input width, a multiple of 32 (default 640)")
    onnx.add_argument("--opset", type=int, default=None, help="ONNX opset (>= 16; default 17)")
    onnx.add_argument("--keypoints", type=int, default=1024,
                      help="keypoints the dense graphs select (NMS, border, top-k) as their "
                           "top_scores / top_indices outputs (default 1024); 0: no selection "
                           "in the graphs, select from 'logits' yourself (faster with OpenVINO: "
                           "docs/bench/engine_graph.md)")
    onnx.add_argument("--nms-radius", type=int, default=2,
                      help="NMS radius of that selection (default 2, the Extractor's; 0: none)")
    onnx.add_argument("--prefix", default=None,
                      help="file name prefix (default clidd_VARIANT_HxW)")
    onnx.add_argument("--out", required=True, help="output folder (created when missing)")
    onnx.add_argument("--overwrite", action="store_true",
                      help="replace the files of an earlier export with the same prefix "
                           "(without it they are kept and the command exits 2)")
    onnx.add_argument("--no-check", dest="check", action="store_false",
                      help="skip onnx.checker (which needs the onnx package)")
    return parser


def run_onnx(args: argparse.Namespace) -> int:
    from ..engines.export import (
        DENSE_GRAPHS,
        OPSET,
        Selection,
        check_net_size,
        check_onnx,
        export_onnx,
        graph_paths,
    )
    from ..extractor import Extractor

    net_size = check_net_size((args.height, args.width))
    if args.keypoints < 0 or args.nms_radius < 0:
        raise ValueError(f"--keypoints and --nms-radius must be >= 0, got {args.keypoints} and "
                         f"{args.nms_radius}")
    extractor = Extractor(args.variant, weights=args.weights, device="cpu", backend="torch")
    prefix = args.prefix or f"clidd_{extractor.variant}_{net_size[0]}x{net_size[1]}"
    out = Path(args.out)
    earlier = [path for path in graph_paths(out, prefix).values() if path.exists()]
    if earlier and not args.overwrite:
        more = f" and {len(earlier) - 1} more files" if len(earlier) > 1 else ""
        raise ValueError(f"{earlier[0]}{more} of an earlier export exist: kept; pass "
                         "--overwrite to replace them, or another --out or --prefix")
    sidecar = export_onnx(extractor.model, net_size, out, prefix,
                          weights=extractor.weights_source,
                          weights_sha256=extractor.weights_sha256(),
                          opset=args.opset or OPSET,
                          selection=Selection(args.keypoints, args.nms_radius)
                          if args.keypoints else None)
    paths = graph_paths(out, prefix)
    if args.check:
        check_onnx(paths)
    checked = "checked with onnx.checker" if args.check else "not checked"
    inside = (f"top {args.keypoints} keypoints after NMS r={args.nms_radius} inside"
              if args.keypoints else "no keypoint selection inside")
    replaced = f", replacing {len(earlier)} files of an earlier export" if earlier else ""
    print(f"clidd-export: {extractor.variant} ({extractor.weights_source} weights) at "
          f"{net_size[1]}x{net_size[0]}, opset {sidecar['opset']}, {inside}, {checked}"
          f"{replaced}:")
    for part in (*DENSE_GRAPHS, "describe", "sidecar"):
        print(f"  {paths[part]}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from ..runtime import configure_openmp

    configure_openmp()  # before torch is imported
    args = build_parser().parse_args(argv)
    try:
        return run_onnx(args)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"clidd-export: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
