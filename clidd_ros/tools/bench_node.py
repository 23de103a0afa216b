"""`clidd-bench node`: what the extractor node costs on top of the Extractor, over real DDS.

1. Overhead: the node runs in this process; images are sent one at a time (the next after the
   previous features arrived) and, per frame, overhead = end-to-end latency (image published
   -> features received) minus the Extractor's own time for that frame.
2. Rate: the node runs as its own process (``clidd-extractor``) and gets images at ``--rate``
   Hz for ``--seconds``; reports frames processed per second and drops (from /diagnostics).
"""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ..model.weights import WeightsError, shipped_state_dict


def add_pipeline_arguments(parser) -> None:
    """Options shared by the node benchmarks (this one and `soak`): what the nodes run."""
    parser.add_argument("--variant", default="A48")
    parser.add_argument("--weights", default=None,
                        help="default: the shipped weights, or random ones (said so) when "
                        "they are not there yet")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--keypoints", type=int, default=1024)


def add_arguments(parser) -> None:
    add_pipeline_arguments(parser)
    parser.add_argument("--frames", type=int, default=200, help="frames for the overhead run")
    parser.add_argument("--rate", type=float, default=30.0, help="input rate of the rate run")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the rate run")


def _weights(args) -> str:
    if args.weights is not None:
        return args.weights
    try:
        shipped_state_dict(args.variant)
        return ""
    except WeightsError:
        print(f"note: no shipped {args.variant} weights yet, using random weights (the cost "
              "of the network does not depend on its values)")
        return "random"


def _image(args) -> np.ndarray:
    rng = np.random.default_rng(0)
    import cv2

    noise = rng.random((args.height, args.width)).astype(np.float32)
    return (cv2.GaussianBlur(noise, (0, 0), 2.0) * 255).astype(np.uint8)


class _Probe:
    """A publisher of images and a collector of features arrival times, in ``context``."""

    def __init__(self, context):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.node import Node
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image, PointCloud2

        self.node = Node("clidd_bench_probe", context=context)
        self.arrivals: dict[int, float] = {}
        self.diagnostics: dict[str, str] = {}
        self.event = threading.Event()
        self.publisher = self.node.create_publisher(Image, "image", qos_profile_sensor_data)
        self.node.create_subscription(PointCloud2, "features", self._on_features, 100)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)

    def _on_features(self, msg) -> None:
        self.arrivals[msg.header.stamp.nanosec] = time.perf_counter()
        self.event.set()

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.endswith(": extractor"):
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def message(self, image, index: int):
        from msg_adapters import numpy_to_image

        msg = numpy_to_image(image, "mono8")
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1, index
        return msg


def _spin(context, *nodes):
    from rclpy.executors import MultiThreadedExecutor

    executor = MultiThreadedExecutor(num_threads=2, context=context)
    for node in nodes:
        executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    return executor


def _wait(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def overhead(args, weights: str) -> dict[str, float]:
    import rclpy
    from rclpy.parameter import Parameter

    from ..nodes.extractor_node import make_node

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = make_node(context, parameter_overrides=[
            Parameter("variant", value=args.variant), Parameter("weights", value=weights),
            Parameter("device", value=args.device),
            Parameter("max_keypoints", value=args.keypoints)])
        extract_ms: dict[int, float] = {}
        process = node.pipeline.process

        def timed(msg):  # the Extractor's own time of each frame, by stamp
            result = process(msg)
            extract_ms[msg.header.stamp.nanosec] = result.features.timings_ms["total"]
            return result

        node.pipeline.process = timed
        probe = _Probe(context)
        executor = _spin(context, node, probe.node)
        image = _image(args)
        if not _wait(lambda: probe.publisher.get_subscription_count() > 0, 30):
            raise RuntimeError("the extractor node never subscribed")
        sent: dict[int, float] = {}
        index = 0
        while len(sent) < args.frames + 10:  # the first 10 warm up
            index += 1
            msg = probe.message(image, index)
            probe.event.clear()
            sent[index] = time.perf_counter()
            probe.publisher.publish(msg)
            probe.event.wait(2.0)  # a frame lost before discovery settles is just skipped
        overheads = [(probe.arrivals[i] - sent[i]) * 1e3 - extract_ms[i]
                     for i in sorted(sent)[10:] if i in probe.arrivals and i in extract_ms]
        e2e = [(probe.arrivals[i] - sent[i]) * 1e3 for i in sorted(sent)[10:]
               if i in probe.arrivals]
        executor.shutdown()
        node.close()
        return {"frames": len(overheads), "e2e_p50": float(np.median(e2e)),
                "extract_p50": float(np.median(list(extract_ms.values())[10:])),
                "overhead_p50": float(np.median(overheads)),
                "overhead_p99": float(np.percentile(overheads, 99))}
    finally:
        rclpy.shutdown(context=context)


def rate_run(args, weights: str) -> dict[str, float]:
    import rclpy

    command = [sys.executable, "-m", "clidd_ros.nodes.extractor_node", "--ros-args",
               "-p", f"variant:={args.variant}", "-p", f"weights:={weights}",
               "-p", f"device:={args.device}", "-p", f"max_keypoints:={args.keypoints}",
               "-p", "diagnostics_period:=0.5"]
    node = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        probe = _Probe(context)
        executor = _spin(context, probe.node)
        image = _image(args)
        if not _wait(lambda: probe.publisher.get_subscription_count() > 0, 60):
            raise RuntimeError("the extractor process never subscribed")
        for index in range(1, 1000):  # warm-up until a frame comes back
            probe.publisher.publish(probe.message(image, index))
            if probe.event.wait(1.0):
                break
        first = index + 1
        time.sleep(0.5)
        frames = int(args.seconds * args.rate)
        start = time.perf_counter()
        for k in range(frames):
            delay = start + k / args.rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            probe.publisher.publish(probe.message(image, first + k))
        duration = time.perf_counter() - start
        time.sleep(1.5)  # the last frame and a diagnostics report
        received = sum(1 for i in probe.arrivals if i >= first)
        executor.shutdown()
        return {"sent": frames, "processed": received, "fps_in": frames / duration,
                "fps_out": received / duration, "diagnostics": dict(probe.diagnostics)}
    finally:
        rclpy.shutdown(context=context)
        node.send_signal(2)
        node.wait(20)


def run(args) -> int:
    weights = _weights(args)
    size = f"{args.width}x{args.height}, {args.keypoints} keypoints, {args.variant}, {args.device}"
    result = overhead(args, weights)
    lines = [f"node overhead ({size}, {result['frames']} frames, one at a time): median "
             f"{result['overhead_p50']:.2f} ms, p99 {result['overhead_p99']:.2f} ms "
             f"(end-to-end p50 {result['e2e_p50']:.1f} ms, Extractor p50 "
             f"{result['extract_p50']:.1f} ms)"]
    print(lines[-1], flush=True)
    rates = rate_run(args, weights)
    diag = rates["diagnostics"]
    lines.append(f"rate ({size}, node process, {rates['fps_in']:.1f} Hz in for "
                 f"{args.seconds:.0f} s): {rates['fps_out']:.1f} FPS processed, "
                 f"{rates['sent'] - rates['processed']} of {rates['sent']} frames not processed "
                 f"(diagnostics: dropped {diag.get('dropped', '?')}, lost in transport "
                 f"{diag.get('lost_in_transport', '?')}, latency p50 "
                 f"{diag.get('latency_p50_ms', '?')} ms p99 {diag.get('latency_p99_ms', '?')} ms)")
    print(lines[-1], flush=True)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "node.md").write_text("\n".join(["# clidd-bench node", "", *[f"- {line}" for
                                                                          line in lines]]) + "\n")
    return 0
