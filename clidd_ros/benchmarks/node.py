"""`clidd-bench node`: what the extractor node costs on top of the Extractor, over real DDS.

1. Overhead: the node runs in this process; images are sent one at a time (the next after the
   previous features arrived) and, per frame, overhead = end-to-end latency (image published
   -> features received) minus the Extractor's own time for that frame (the wall time of
   the Extractor call), and the node's own part of it (its /diagnostics): the rest is DDS
   and rclpy. Interleaved with the node's frames, the floor: an echo node that republishes a
   features message of the same size at once, i.e. what rclpy and DDS cost alone, back to
   back. (Right after ~15-25 ms of other work, or of sleep, the same round trip costs this
   VM up to twice as much: cold caches, idle vCPUs.)
2. The node as its own process (``clidd-extractor``): first the overhead again, one image at
   a time (median end-to-end minus the median Extractor time the node reports in
   /diagnostics), then images at ``--rate`` Hz for ``--seconds``: frames processed per second
   and drops (from /diagnostics).

With ``--cameras N`` (2 or 4) it measures a camera rig instead, in one run: one extractor
process with ``cameras: [cam0 ... camN-1]`` (the frames of one instant in one batch), then N
single-camera extractor processes (the same cameras, remapped), each fed N cameras at
``--camera-rate`` Hz (15) per camera for ``--seconds``: features per second, and latency
(image published -> its features received) p50 / p99 over all cameras.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..model.weights import WeightsError, shipped_state_dict
from ..timing import wait_until
from .measure import bullets, load_average, run_header, write_report

STARTUP_TIMEOUT_S = 90.0


def add_pipeline_arguments(parser) -> None:
    """Options shared by the node benchmarks (this one and `soak`): what the nodes run."""
    parser.add_argument("--variant", default="A48")
    parser.add_argument("--weights", default=None,
                        help="default: the shipped weights, or random ones (said so) when "
                        "they are not there yet")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backend", default="torch",
                        help="the node's backend parameter (default torch, the reference; "
                        "auto, onnxruntime, openvino, triton)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--keypoints", type=int, default=1024)


def add_arguments(parser) -> None:
    add_pipeline_arguments(parser)
    parser.add_argument("--frames", type=int, default=200, help="frames for the overhead run")
    parser.add_argument("--rate", type=float, default=30.0, help="input rate of the rate run")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the rate run")
    parser.add_argument("--cameras", type=int, default=0, choices=(0, 2, 4),
                        help="compare one rig extractor batching this many cameras with as "
                        "many single-camera extractor processes (0: the single-camera phases)")
    parser.add_argument("--camera-rate", type=float, default=15.0,
                        help="--cameras: input rate per camera (Hz)")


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

    def __init__(self, context, image_topic: str = "image", features_topic: str = "features"):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.node import Node
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image, PointCloud2

        # No parameter services: they would only enlarge the wait set the probe's executor
        # rebuilds for every message, i.e. inflate the measured overhead.
        self.node = Node(f"clidd_bench_probe_{image_topic}", context=context,
                         start_parameter_services=False)
        self.arrivals: dict[int, float] = {}
        self.diagnostics: dict[str, str] = {}
        self.event = threading.Event()
        self.publisher = self.node.create_publisher(Image, image_topic, qos_profile_sensor_data)
        self.node.create_subscription(PointCloud2, features_topic, self._on_features, 100)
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
    """Spin ``nodes`` on one background thread, as the node processes do (run_node)."""
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)

    def spin() -> None:
        try:
            executor.spin()
        except ExternalShutdownException:  # the context was shut down first (error paths)
            pass

    threading.Thread(target=spin, daemon=True).start()
    return executor


def _one_at_a_time(probe: _Probe, image, frames: int, warmup: int = 10) -> dict[int, float]:
    """Send ``warmup + frames`` images, each after the previous features arrived (or 2 s);
    returns the send times of the measured ones by index."""
    if not wait_until(lambda: probe.publisher.get_subscription_count() > 0, 30):
        raise RuntimeError("nothing subscribed to the probe's images")
    sent: dict[int, float] = {}
    for index in range(1, warmup + frames + 1):
        msg = probe.message(image, index)
        probe.event.clear()
        sent[index] = time.perf_counter()
        probe.publisher.publish(msg)
        probe.event.wait(2.0)  # a frame lost before discovery settles is just skipped
    return {i: t for i, t in sent.items() if i > warmup}


def _round_trip(probe: _Probe, msg) -> float | None:
    """Publish ``msg`` and wait (2 s at most) for the features with its stamp: ms or None."""
    probe.event.clear()
    sent = time.perf_counter()
    probe.publisher.publish(msg)
    probe.event.wait(2.0)
    arrived = probe.arrivals.pop(msg.header.stamp.nanosec, None)
    return None if arrived is None else (arrived - sent) * 1e3


def overhead(args, weights: str, warmup: int = 10) -> dict[str, float]:
    """Phase 1 (see the module docstring), interleaved frame by frame with the echo floor so
    that the VM's drifting speed affects both alike."""
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, PointCloud2

    from msg_adapters import features_to_pointcloud2

    from ..nodes.extractor_node import make_node

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = make_node(context, parameter_overrides=[
            Parameter("variant", value=args.variant), Parameter("weights", value=weights),
            Parameter("device", value=args.device), Parameter("backend", value=args.backend),
            Parameter("max_keypoints", value=args.keypoints),
            Parameter("diagnostics_period", value=0.5)])
        extract_ms: dict[int, float] = {}
        last_features = []
        process = node.pipeline.process

        def timed(msg):  # the Extractor's own time of each frame, by stamp
            result = process(msg)
            extract_ms[msg.header.stamp.nanosec] = result.features.timings_ms["total"]
            last_features[:] = [result.features, result.variant]
            return result

        node.pipeline.process = timed
        echo = Node("clidd_bench_echo", context=context, start_parameter_services=False)
        echo_pub = echo.create_publisher(PointCloud2, "features_echo", 10)
        echoed = []

        def republish(msg) -> None:  # the node's last features, packed once, sent at once
            if not echoed:
                features, variant = last_features
                echoed.append(features_to_pointcloud2(
                    features.keypoints, features.scores, features.descriptors, None, variant))
            echoed[0].header = msg.header
            echo_pub.publish(echoed[0])

        echo.create_subscription(Image, "image_echo", republish, qos_profile_sensor_data)
        probe = _Probe(context)
        echo_probe = _Probe(context, "image_echo", "features_echo")
        executor = _spin(context, node, echo, probe.node, echo_probe.node)
        if not wait_until(lambda: probe.publisher.get_subscription_count() > 0
                     and echo_probe.publisher.get_subscription_count() > 0, 30):
            raise RuntimeError("nothing subscribed to the probe's images")
        image = _image(args)
        rows = []
        for index in range(1, warmup + args.frames + 1):
            node_ms = _round_trip(probe, probe.message(image, index))
            if node_ms is None or index not in extract_ms:
                continue  # a frame lost before discovery settled
            echo_ms = _round_trip(echo_probe, probe.message(image, index))
            if index > warmup and echo_ms is not None:
                rows.append((node_ms - extract_ms[index], echo_ms, node_ms, extract_ms[index]))
        time.sleep(1.0)  # a diagnostics report that covers these frames
        own = float(probe.diagnostics.get("own_overhead_p50_ms", "nan"))
        executor.shutdown()
        node.close()
        if not rows:
            raise RuntimeError("no frame made the round trip")
        overheads, floor, e2e, extract = (np.asarray(column) for column in zip(*rows))
        return {"frames": len(rows), "e2e_p50": float(np.median(e2e)),
                "extract_p50": float(np.median(extract)), "own_p50": own,
                "overhead_p50": float(np.median(overheads)),
                "overhead_p99": float(np.percentile(overheads, 99)),
                "floor_p50": float(np.median(floor)), "floor_p99": float(np.percentile(floor, 99)),
                "features_bytes": len(echoed[0].data)}
    finally:
        rclpy.shutdown(context=context)


def extractor_command(args, weights: str) -> list[str]:
    """The extractor node process the benchmarks start (diagnostics twice a second)."""
    command = [sys.executable, "-m", "clidd_ros.nodes.extractor_node", "--ros-args",
               "-p", f"variant:={args.variant}", "-p", f"device:={args.device}",
               "-p", f"backend:={args.backend}",
               "-p", f"max_keypoints:={args.keypoints}", "-p", "diagnostics_period:=0.5"]
    if weights:  # rcl refuses an empty override ("weights:="); empty is the default anyway
        command += ["-p", f"weights:={weights}"]
    return command


def rate_run(args, weights: str) -> dict[str, float]:
    import rclpy

    command = extractor_command(args, weights)
    log = tempfile.TemporaryFile()
    node = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        probe = _Probe(context)
        executor = _spin(context, probe.node)
        image = _image(args)
        index = 0
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not probe.event.is_set():  # until the node process answers a frame
            if node.poll() is not None or time.monotonic() > deadline:
                log.seek(0)
                raise RuntimeError("the extractor process "
                                   + (f"exited with {node.returncode}" if node.returncode
                                      is not None else f"answered no image in "
                                      f"{STARTUP_TIMEOUT_S:.0f} s")
                                   + ": " + log.read().decode(errors="replace")[-2000:])
            index += 1
            probe.publisher.publish(probe.message(image, index))
            probe.event.wait(1.0)
        sent = _one_at_a_time(probe, image, args.frames)
        e2e = [(probe.arrivals[i] - t) * 1e3 for i, t in sent.items() if i in probe.arrivals]
        time.sleep(1.5)  # a diagnostics report that covers these frames
        extract_p50 = float(probe.diagnostics.get("extract_p50_ms", "nan"))
        own_p50 = float(probe.diagnostics.get("own_overhead_p50_ms", "nan"))
        first = max(sent) + 1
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
                "fps_out": received / duration, "diagnostics": dict(probe.diagnostics),
                "e2e_p50": float(np.median(e2e)), "extract_p50": extract_p50,
                "own_p50": own_p50}
    finally:
        rclpy.shutdown(context=context)
        node.send_signal(2)
        node.wait(20)
        log.close()


class _RigProbe:
    """Publishers of ``camK/image`` and arrival times of ``camK/features`` by (camera, index)."""

    def __init__(self, context, cameras: int):
        from rclpy.node import Node
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image, PointCloud2

        self.node = Node("clidd_bench_rig_probe", context=context,
                         start_parameter_services=False)
        self.arrivals: dict[tuple[int, int], float] = {}
        self.publishers = [self.node.create_publisher(Image, f"cam{k}/image",
                                                      qos_profile_sensor_data)
                           for k in range(cameras)]
        for k in range(cameras):
            self.node.create_subscription(
                PointCloud2, f"cam{k}/features",
                lambda msg, k=k: self.arrivals.setdefault((k, msg.header.stamp.nanosec),
                                                          time.perf_counter()), 100)

    def publish_set(self, image, index: int) -> float:
        """The same image on every camera with one stamp; the send time."""
        from msg_adapters import numpy_to_image

        msg = numpy_to_image(image, "mono8")
        msg.header.stamp.sec, msg.header.stamp.nanosec = 2, index
        sent = time.perf_counter()
        for publisher in self.publishers:
            publisher.publish(msg)
        return sent

    def answered(self, index: int) -> bool:
        """Every camera's features of set ``index`` arrived."""
        return all((k, index) in self.arrivals for k in range(len(self.publishers)))


def _rig_commands(args, weights: str, rig: bool) -> list[list[str]]:
    """One extractor batching the cameras, or one extractor process per camera."""
    names = [f"cam{k}" for k in range(args.cameras)]
    if rig:
        return [extractor_command(args, weights) + ["-p", f"cameras:=[{','.join(names)}]"]]
    return [extractor_command(args, weights) + [
        "-r", f"__node:=clidd_extractor_{name}", "-r", f"image:={name}/image",
        "-r", f"features:={name}/features"] for name in names]


def rig_rate_run(args, weights: str, rig: bool) -> dict[str, float]:
    """N cameras at --camera-rate for --seconds into the processes of ``_rig_commands``."""
    import rclpy

    logs = [tempfile.TemporaryFile() for _ in range(1 if rig else args.cameras)]
    nodes = [subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
             for command, log in zip(_rig_commands(args, weights, rig), logs, strict=True)]
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        probe = _RigProbe(context, args.cameras)
        executor = _spin(context, probe.node)
        image = _image(args)
        index, deadline = 0, time.monotonic() + STARTUP_TIMEOUT_S
        while not all(any(c == k for c, _ in list(probe.arrivals))  # every camera answered
                      for k in range(args.cameras)):
            failed = [node.returncode for node in nodes if node.poll() is not None]
            if failed or time.monotonic() > deadline:
                logs[0].seek(0)
                raise RuntimeError(f"extractor process(es) exited {failed} or answered no set "
                                   f"in {STARTUP_TIMEOUT_S:.0f} s: "
                                   + logs[0].read().decode(errors="replace")[-2000:])
            index += 1
            probe.publish_set(image, index)
            wait_until(lambda i=index: probe.answered(i), 1.0)
        warm_up = range(index + 1, index + 11)  # sets one at a time
        for index in warm_up:
            probe.publish_set(image, index)
            wait_until(lambda i=index: probe.answered(i), 2.0)
        first = warm_up[-1] + 1
        frames = int(args.seconds * args.camera_rate)
        sent = {}
        start = time.perf_counter()
        for k in range(frames):
            delay = start + k / args.camera_rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent[first + k] = probe.publish_set(image, first + k)
        duration = max(time.perf_counter() - start, frames / args.camera_rate)
        time.sleep(2.0)  # the last sets
        executor.shutdown()
        latencies = [(probe.arrivals[c, i] - t) * 1e3 for i, t in sent.items()
                     for c in range(args.cameras) if (c, i) in probe.arrivals]
        received = len(latencies)
        return {"sent": frames * args.cameras, "processed": received,
                "fps_in": frames * args.cameras / duration, "fps_out": received / duration,
                "latency_p50": float(np.median(latencies)) if latencies else float("nan"),
                "latency_p99": (float(np.percentile(latencies, 99)) if latencies
                                else float("nan"))}
    finally:
        rclpy.shutdown(context=context)
        for node in nodes:
            node.send_signal(2)
        for node, log in zip(nodes, logs, strict=True):
            node.wait(20)
            log.close()


def run_rig(args, header: list[str], weights: str) -> int:
    size = (f"{args.width}x{args.height}, {args.keypoints} keypoints, {args.variant}, "
            f"{args.device}/{args.backend}, {args.cameras} cameras at {args.camera_rate:g} Hz each")
    lines = []
    for rig in (True, False):
        r = rig_rate_run(args, weights, rig)
        what = ("one rig extractor (one batch per set)" if rig else
                f"{args.cameras} single-camera extractor processes")
        lines.append(f"{what} ({size}, {args.seconds:g} s): {r['fps_out']:.1f} features/s of "
                     f"{r['fps_in']:.1f} images/s in, {r['sent'] - r['processed']} of "
                     f"{r['sent']} not processed, latency p50 {r['latency_p50']:.1f} ms, p99 "
                     f"{r['latency_p99']:.1f} ms")
        print(lines[-1], flush=True)
    if hasattr(os, "getloadavg"):
        lines.append(f"load average (1/5/15 min) at the end: {load_average()}")
    if args.out:
        write_report(Path(args.out) / f"rig{args.cameras}.md",
                     f"clidd-bench node --cameras {args.cameras}", header, bullets(lines))
    return 0


def run(args) -> int:
    header = run_header()  # the load before we add any
    if args.cameras:
        return run_rig(args, header, _weights(args))
    weights = _weights(args)
    size = (f"{args.width}x{args.height}, {args.keypoints} keypoints, {args.variant}, "
            f"{args.device}/{args.backend}")
    result = overhead(args, weights)
    lines = [f"node overhead ({size}, {result['frames']} frames, one at a time): median "
             f"{result['overhead_p50']:.2f} ms, p99 {result['overhead_p99']:.2f} ms "
             f"(end-to-end p50 {result['e2e_p50']:.1f} ms, Extractor p50 "
             f"{result['extract_p50']:.1f} ms)",
             f"of which in the node (its /diagnostics own_overhead_p50_ms: hand-off to the "
             f"worker, image conversion, packing, publishing): {result['own_p50']:.2f} ms; the "
             f"rest, {result['overhead_p50'] - result['own_p50']:.2f} ms, is DDS delivery both "
             f"ways and the dispatch of both messages by rclpy's executor",
             f"transport floor (an echo node republishing a {result['features_bytes'] / 1024:.0f}"
             f" KiB features message at once, its frames interleaved with the node's): median "
             f"{result['floor_p50']:.2f} ms, p99 {result['floor_p99']:.2f} ms (right after "
             f"~15 ms of other work, as in the node, the same round trip costs more)"]
    print(*lines, sep="\n", flush=True)
    rates = rate_run(args, weights)
    diag = rates["diagnostics"]
    lines.append(f"node overhead across processes ({size}, the node as its own process, "
                 f"{args.frames} frames one at a time): end-to-end p50 {rates['e2e_p50']:.2f} ms "
                 f"- Extractor p50 {rates['extract_p50']:.2f} ms (its /diagnostics) = "
                 f"{rates['e2e_p50'] - rates['extract_p50']:.2f} ms, of which in the node "
                 f"{rates['own_p50']:.2f} ms (its own_overhead_p50_ms)")
    lines.append(f"rate ({size}, node process, {rates['fps_in']:.1f} Hz in for "
                 f"{args.seconds:.0f} s): {rates['fps_out']:.1f} FPS processed, "
                 f"{rates['sent'] - rates['processed']} of {rates['sent']} frames not processed "
                 f"(diagnostics: dropped {diag.get('dropped', '?')}, lost in transport "
                 f"{diag.get('lost_in_transport', '?')}, latency p50 "
                 f"{diag.get('latency_p50_ms', '?')} ms p99 {diag.get('latency_p99_ms', '?')} ms)")
    print(*lines[-2:], sep="\n", flush=True)
    if args.out:
        write_report(Path(args.out) / "node.md", "clidd-bench node", header, bullets(lines))
    return 0
