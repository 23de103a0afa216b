"""`clidd-bench adapters`: cost of msg_adapters' packing, unpacking and image conversion.

For each case: median and best time per call, and the bytes the call allocates (tracemalloc
peak; numpy and array.array report their buffers to it), which for these conversions is the
bytes copied. "view" says whether the result shares memory with the message (zero-copy).
Targets: < 5 ms per 10k-feature message; zero copies for contiguous mono8/rgb8.
"""
from __future__ import annotations

import argparse
import statistics
import tracemalloc
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import msg_adapters as ma

from ..report import markdown_table, write_csv
from ..timing import time_calls

FEATURE_TARGET_MS = 5.0


@dataclass
class Result:
    case: str
    median_ms: float
    best_ms: float
    allocated_bytes: int
    view: str  # "yes" / "no" / "" where sharing memory does not apply
    must_be_view: bool = False  # the zero-copy target applies to this case


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--features", type=int, default=10_000, help="keypoints per message")
    parser.add_argument("--dim", type=int, default=128, help="descriptor dimension D")
    parser.add_argument("--width", type=int, default=1280, help="image width")
    parser.add_argument("--height", type=int, default=720, help="image height")
    parser.add_argument("--repeat", type=int, default=30, help="timed calls per case")
    parser.add_argument("--flavour", choices=("rclpy", "rosbags"), default="rclpy",
                        help="message classes to build (rclpy needs sensor_msgs)")


def _message_classes(flavour: str) -> dict[str, type]:
    if flavour == "rosbags":
        from rosbags.typesys import Stores, get_typestore

        types = get_typestore(Stores.ROS2_JAZZY).types
        return {"cloud": types["sensor_msgs/msg/PointCloud2"],
                "field": types["sensor_msgs/msg/PointField"],
                "image": types["sensor_msgs/msg/Image"]}
    from sensor_msgs.msg import Image, PointCloud2, PointField

    return {"cloud": PointCloud2, "field": PointField, "image": Image}


def _measure(case: str, call, repeat: int, shares_with=None, must_be_view=False) -> Result:
    """Time ``call`` ``repeat`` times after a warm-up (first-call imports and caches are not
    the steady state), then measure one more call's allocations."""
    times = time_calls(call, repeat)
    tracemalloc.start()
    result = call()
    allocated = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    view = "" if shares_with is None else (
        "yes" if np.shares_memory(result, np.frombuffer(shares_with, np.uint8)) else "no")
    return Result(case, statistics.median(times), min(times), allocated, view, must_be_view)


def _feature_cases(args, classes) -> list[Result]:
    rng = np.random.default_rng(0)
    keypoints = (rng.random((args.features, 2)) * [args.width, args.height]).astype(np.float32)
    scores = rng.random(args.features).astype(np.float32)
    descriptors = rng.standard_normal((args.features, args.dim)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    results = []
    for encoding in ma.DESCRIPTOR_ENCODINGS:
        def pack(encoding=encoding):
            return ma.features_to_pointcloud2(keypoints, scores, descriptors, None, "A48",
                                              encoding, classes["cloud"], classes["field"])

        label = f"{args.features}x{args.dim} {encoding}"
        results.append(_measure(f"pack features {label}", pack, args.repeat))
        msg = pack()
        results.append(_measure(f"unpack features {label}",
                                lambda msg=msg: ma.pointcloud2_to_features(msg).descriptors,
                                args.repeat, shares_with=msg.data))
    return results


def _image_cases(args, classes) -> list[Result]:
    rng = np.random.default_rng(1)
    size = f"{args.width}x{args.height}"
    results = []
    for encoding, channels in (("bgr8", 3), ("rgb8", 3), ("mono8", 1)):
        shape = (args.height, args.width, channels)[: 2 + (channels > 1)]
        pixels = rng.integers(0, 256, shape, dtype=np.uint8)
        msg = ma.numpy_to_image(pixels, encoding, msg_cls=classes["image"])
        results.append(_measure(f"image_to_numpy {encoding} {size}",
                                lambda msg=msg: ma.image_to_numpy(msg), args.repeat,
                                shares_with=msg.data, must_be_view=True))
        results.append(_measure(f"image_msg_to_extractor_input {encoding} {size}",
                                lambda msg=msg: ma.image_msg_to_extractor_input(msg),
                                args.repeat, shares_with=msg.data,
                                must_be_view=encoding != "bgr8"))  # bgr -> rgb must copy
        if encoding == "bgr8":
            results.append(_measure(
                f"numpy_to_image {encoding} {size}",
                lambda pixels=pixels: ma.numpy_to_image(pixels, "bgr8", msg_cls=classes["image"]),
                args.repeat))
    return results


COLUMNS = (("case", "case", ""), ("median ms", "median_ms", ".3f"), ("best ms", "best_ms", ".3f"),
           ("allocated (copied) bytes", "allocated_bytes", ",d"), ("view of msg", "view", ""))


def _table(results: list[Result]) -> str:
    return markdown_table([asdict(r) for r in results], COLUMNS)


def run(args: argparse.Namespace) -> int:
    classes = _message_classes(args.flavour)
    results = _feature_cases(args, classes) + _image_cases(args, classes)
    header = (f"msg_adapters, {args.flavour} message classes, {args.repeat} calls per case, "
              f"numpy {np.__version__}")
    print(header)
    print(_table(results))
    slow = [r.case for r in results
            if r.case.startswith(("pack", "unpack")) and r.median_ms > FEATURE_TARGET_MS]
    copied = [r.case for r in results if r.must_be_view and r.view == "no"]
    for problem in ([f"over {FEATURE_TARGET_MS} ms: {case}" for case in slow]
                    + [f"copies: {case}" for case in copied]):
        print(f"target missed, {problem}")
    if args.out:
        out = Path(args.out)
        write_csv(out / "adapters.csv", [asdict(r) for r in results],
                  ("case", "median_ms", "best_ms", "allocated_bytes", "view"))
        (out / "adapters.md").write_text(header + "\n\n" + _table(results) + "\n")
    return 0
