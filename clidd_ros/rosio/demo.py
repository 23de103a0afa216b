"""The demo (`make demo`, :func:`run`): a bag replayed over DDS into the extractor and matcher
nodes, live.

Starts ``clidd-extractor`` (A48, shipped weights, CPU) and ``clidd-matcher`` as separate
processes under the ``/clidd_demo`` namespace, replays the bag's mono image topic into them
at its recorded rate (``clidd-bag play``, a third process), prints a line per frame (keypoints,
matches, latency, ground-truth accuracy when the bag carries homographies) and a summary, and
writes an output bag (features + matches, MCAP), a PNG of one frame pair's matches and the
node logs into one folder, which it names. Ends by itself; Ctrl-C ends it early and keeps
what came in. Exit status: 0 when frames came out, 1 when none did, 2 for a setup problem
(missing shipped weights, bad bag).
"""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from msg_adapters import image_msg_to_extractor_input

from ..bagio import BagError, BagReader, BagWriter
from ..bagio.messages import matrix_from_message
from ..bagtools.fixtures import HOMOGRAPHY_TOPIC
from ..model.weights import WeightsError, shipped_state_dict
from ..pipeline import draw_matches
from ..render import apply_homography
from ..runtime import rmw_problem

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BAG = REPO / "bags" / "planar_flight"
NAMESPACE = "/clidd_demo"
FEATURES = f"{NAMESPACE}/features"
MATCHES = f"{NAMESPACE}/matches"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
GT_PIXELS = 3.0
READY_TIMEOUT = 120.0
IDLE_AFTER_PLAY = 3.0
PLAY_WAIT_S = 30


@dataclass
class Frame:
    """What the monitor saw of one image stamp."""

    image_msg: object = None  # converted only for the PNG
    image_at: float | None = None
    keypoints: int | None = None
    features_at: float | None = None
    matches: int | None = None
    matches_at: float | None = None
    gt_fraction: float | None = None


@dataclass
class Record:
    frames: dict[int, Frame] = field(default_factory=dict)
    diagnostics: dict[str, dict[str, str]] = field(default_factory=dict)
    # (matches, stamp0, stamp1, keypoints0, keypoints1) of every matched pair: the PNG shows
    # the best pair whose two images the monitor also received (best-effort QoS may miss one).
    pairs: list[tuple] = field(default_factory=list)

    def frame(self, stamp_ns: int) -> Frame:
        return self.frames.setdefault(stamp_ns, Frame())


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def read_bag(bag: Path, topic: str) -> tuple[int, dict[int, np.ndarray]]:
    """(images on ``topic``, ground-truth homography to frame 0 per image header stamp in ns,
    empty unless the bag has them)."""
    with BagReader(bag) as reader:
        topics = reader.topics()
        if topic not in topics:
            raise BagError(f"{bag}: no topic {topic!r} (topics: {', '.join(sorted(topics))})")
        if HOMOGRAPHY_TOPIC not in topics:
            return topics[topic].count, {}
        homographies, stamps = [], []
        for conn, _, raw in reader.messages(reader.connections_for([HOMOGRAPHY_TOPIC])):
            homographies.append(matrix_from_message(reader.deserialize(raw, conn.msgtype)))
        for conn, _, raw in reader.messages(reader.connections_for([topic])):
            stamps.append(_stamp_ns(reader.deserialize(raw, conn.msgtype).header))
    return topics[topic].count, dict(zip(stamps, homographies, strict=False))


def first_image(bag: Path, topic: str) -> np.ndarray | None:
    """The bag's first image on ``topic`` as the extractor node receives it."""
    with BagReader(bag) as reader:
        for conn, _, raw in reader.messages(reader.connections_for([topic])):
            return image_msg_to_extractor_input(reader.deserialize(raw, conn.msgtype))
    return None


def gt_fraction(ground_truth, stamp0: int, stamp1: int, points0, points1) -> float | None:
    """Fraction of matches whose frame-1 point maps within GT_PIXELS of its frame-0 point."""
    if stamp0 not in ground_truth or stamp1 not in ground_truth or len(points0) == 0:
        return None
    h = np.linalg.inv(ground_truth[stamp0]) @ ground_truth[stamp1]  # frame 1 -> frame 0
    error = np.linalg.norm(apply_homography(h, points1) - points0, axis=1)
    return float((error < GT_PIXELS).mean())


class Monitor:
    """A private rclpy context that watches images, features, matches and /diagnostics,
    writes features and matches (serialized, unchanged) to the output bag and prints."""

    def __init__(self, topic: str, bag: BagWriter, ground_truth: dict):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image, PointCloud2

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)  # ROS_DOMAIN_ID from the environment, as the nodes
        self.node = rclpy.create_node("clidd_demo_monitor", context=self.context)
        self.record = Record()
        self._bag = bag
        self._gt = ground_truth
        self._lock = threading.Lock()
        self._connections = {name: bag.add_topic(name, POINTCLOUD2) for name in
                             (FEATURES, MATCHES)}
        self.last_output = time.monotonic()
        keep_all = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        sensor = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.node.create_subscription(Image, topic, self._on_image, sensor)
        self.node.create_subscription(PointCloud2, FEATURES, self._on_features, keep_all,
                                      raw=True)
        self.node.create_subscription(PointCloud2, MATCHES, self._on_matches, keep_all,
                                      raw=True)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def ready(self, topic: str) -> bool:
        """Both nodes up, connected, and the extractor done loading (it reports)."""
        return (self.node.count_subscribers(topic) >= 2 and
                self.node.count_subscribers(FEATURES) >= 2 and
                self.node.count_publishers(MATCHES) >= 1 and
                any(name.endswith(": extractor") for name in self.record.diagnostics))

    def _decode(self, raw: bytes):
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import PointCloud2

        return deserialize_message(raw, PointCloud2)

    def _on_image(self, msg) -> None:
        with self._lock:
            frame = self.record.frame(_stamp_ns(msg.header))
            frame.image_at = time.perf_counter()
            frame.image_msg = msg

    def _on_features(self, raw: bytes) -> None:
        from msg_adapters import pointcloud2_to_features

        now = time.perf_counter()
        msg = self._decode(raw)
        stamp = _stamp_ns(msg.header)
        with self._lock:
            self._bag.write(self._connections[FEATURES], time.time_ns(), raw)
            frame = self.record.frame(stamp)
            frame.features_at, frame.keypoints = now, len(pointcloud2_to_features(msg).scores)
            self.last_output = time.monotonic()
            if stamp == min(self.record.frames):
                print(f"frame {self._index(stamp):3d}: {frame.keypoints:4d} keypoints, "
                      f"latency {self._latency(frame.image_at, now)} (first frame: nothing to "
                      "match yet)", flush=True)

    def _on_matches(self, raw: bytes) -> None:
        from msg_adapters import pointcloud2_to_matches

        now = time.perf_counter()
        decoded = pointcloud2_to_matches(self._decode(raw))
        stamp0 = decoded.stamp0[0] * 1_000_000_000 + decoded.stamp0[1]
        stamp1 = _stamp_ns(decoded.header)
        count = len(decoded.confidence)
        fraction = gt_fraction(self._gt, stamp0, stamp1, decoded.keypoints0, decoded.keypoints1)
        with self._lock:
            self._bag.write(self._connections[MATCHES], time.time_ns(), raw)
            frame = self.record.frame(stamp1)
            frame.matches, frame.matches_at, frame.gt_fraction = count, now, fraction
            self.last_output = time.monotonic()
            self.record.pairs.append((count, stamp0, stamp1, decoded.keypoints0.copy(),
                                      decoded.keypoints1.copy()))
            gt = f", {fraction:6.1%} within {GT_PIXELS:.0f} px" if fraction is not None else ""
            print(f"frame {self._index(stamp1):3d}: {frame.keypoints or 0:4d} keypoints, "
                  f"{count:4d} matches{gt}, latency features "
                  f"{self._latency(frame.image_at, frame.features_at)} matches "
                  f"{self._latency(frame.image_at, now)}", flush=True)

    def _on_diagnostics(self, msg) -> None:
        with self._lock:
            for status in msg.status:
                self.record.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    def _index(self, stamp: int) -> int:
        return sorted(self.record.frames).index(stamp) + 1

    @staticmethod
    def _latency(start: float | None, end: float | None) -> str:
        return f"{(end - start) * 1e3:6.1f} ms" if start and end else "   n/a   "

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)


def writers_matched(out: Path) -> bool:
    """The nodes' own logs say their writers reach the matcher and this monitor: DDS matches
    each end on its own, and what a writer publishes before its end is made is not sent."""
    return (f"{FEATURES}: matched with 2 subscribers" in (out / "extractor.log").read_text()
            and f"{MATCHES}: matched with 1 subscriber" in (out / "matcher.log").read_text())


def ready_line(log: Path) -> str:
    """The extractor's "ready: ..." log line (what it chose and how long it took), without
    the logger's prefix."""
    return next((line.split("]: ", 1)[1] for line in log.read_text().splitlines()
                 if "]: ready: " in line), "ready")


def start_node(module: str, ros_args: list[str], log: Path) -> subprocess.Popen:
    handle = open(log, "w")
    return subprocess.Popen([sys.executable, "-m", f"clidd_ros.nodes.{module}", "--ros-args",
                             "-r", f"__ns:={NAMESPACE}", *ros_args],
                            stdout=handle, stderr=subprocess.STDOUT)


def stop_node(process: subprocess.Popen, timeout: float = 15.0) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


def _unreceived(played: int, extractor: dict[str, str]) -> str:
    """Frames played that the extractor never counted as received (published before its
    reader was matched, or lost on the way), from its last diagnostics."""
    received = extractor.get("received")
    return str(max(played - int(received), 0)) if received is not None else "?"


def summary(record: Record, played: int, seconds: float) -> list[str]:
    frames = [record.frames[s] for s in sorted(record.frames)]
    out = [f for f in frames if f.keypoints is not None]
    latency = [(f.features_at - f.image_at) * 1e3 for f in out if f.image_at]
    # what the matcher node adds: the features of a frame seen here -> its matches seen here
    matcher_ms = [(f.matches_at - f.features_at) * 1e3 for f in out if f.matches_at]
    keypoints = [f.keypoints for f in out]
    matches = [f.matches for f in frames if f.matches is not None]
    gt = [f.gt_fraction for f in frames if f.gt_fraction is not None]
    extractor = next((v for k, v in record.diagnostics.items() if k.endswith(": extractor")), {})

    def p(values, q):
        return f"{np.percentile(values, q):.1f}" if values else "n/a"

    lines = [f"frames in {played}, frames out {len(out)}, matched pairs {len(matches)} "
             f"in {seconds:.1f} s",
             f"drops: {played - len(out)} frames without features (never reached the "
             f"extractor {_unreceived(played, extractor)}; extractor: dropped "
             f"{extractor.get('dropped', '?')}, lost in transport "
             f"{extractor.get('lost_in_transport', '?')}, malformed "
             f"{extractor.get('malformed', '?')})",
             f"keypoints p50 {p(keypoints, 50)}, matches p50 {p(matches, 50)}",
             f"latency image -> features p50 {p(latency, 50)} ms, p99 {p(latency, 99)} ms",
             f"latency features -> matches p50 {p(matcher_ms, 50)} ms, p99 {p(matcher_ms, 99)} ms"]
    if gt:
        lines.append(f"ground truth: {np.mean(gt):.1%} of matches within {GT_PIXELS:.0f} px "
                     f"(mean over {len(gt)} pairs)")
    return lines


def run(args) -> int:
    problem = rmw_problem()  # rcl would end the process at `import rclpy`
    if problem:
        print(f"clidd-demo: {problem}", file=sys.stderr)
        return 2
    if not args.weights:
        try:
            shipped_state_dict("A48")
        except WeightsError as exc:
            print(f"make demo needs the shipped A48 weights: {exc}", file=sys.stderr)
            return 2
    try:
        frames_in_bag, ground_truth = read_bag(args.bag, args.topic)
    except BagError as exc:
        print(f"clidd-demo: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("demo_output") / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    print(f"clidd demo: replaying {args.bag} ({args.topic}) into extractor + matcher; "
          f"output folder {out.resolve()}", flush=True)
    image = first_image(args.bag, args.topic)
    # The extractor gets ready for the bag's size before it subscribes (backend auto times
    # torch and the installed engines there: seconds on a new machine), so no frame is lost.
    warmup = [] if image is None else ["-p", f"warmup_size:=[{image.shape[1]}, {image.shape[0]}]"]
    if image is not None:
        print(f"extractor: getting ready for {image.shape[1]}x{image.shape[0]} images",
              flush=True)
    # rcl cannot parse an empty `-p weights:=`; the node's default "" means shipped weights.
    weights = ["-p", f"weights:={args.weights}"] if args.weights else []
    nodes = [start_node("extractor_node", ["-r", f"image:={args.topic}", "-p", "variant:=A48",
                                           *weights, "-p", "device:=cpu", *warmup],
                        out / "extractor.log"),
             start_node("matcher_node", [], out / "matcher.log")]
    played, start, interrupted = None, time.perf_counter(), False
    with BagWriter(out / "features_matches", overwrite=True,
                   custom_data={"demo_input": str(args.bag)}) as bag:
        monitor = Monitor(args.topic, bag, ground_truth)
        try:
            deadline = time.monotonic() + READY_TIMEOUT
            while not (monitor.ready(args.topic) and writers_matched(out)):
                failed = [p for p in nodes if p.poll() is not None]
                if failed or time.monotonic() > deadline:
                    print(f"clidd-demo: the nodes did not come up; see {out}/extractor.log and "
                          f"{out}/matcher.log", file=sys.stderr)
                    return 2
                time.sleep(0.1)
            print(f"extractor {ready_line(out / 'extractor.log')}", flush=True)
            start = time.perf_counter()
            # Bounded (a player that never exits must not hang the demo): the subscriber wait,
            # the start delay, 2 s per frame at the replay speed factor, and a margin.
            play_timeout = PLAY_WAIT_S + 2 + frames_in_bag * 2.0 / max(args.rate, 1e-3) + 60
            try:
                player = subprocess.run([sys.executable, "-m", "clidd_ros.tools.bag_cli", "play",
                                         str(args.bag), "--topics", args.topic, "--rate",
                                         str(args.rate), "--wait-for-subscribers",
                                         str(PLAY_WAIT_S), "--subscribers", "2",
                                         "--start-delay", "2"],
                                        stdout=subprocess.DEVNULL, timeout=play_timeout)
                if player.returncode == 0:
                    played = frames_in_bag
            except subprocess.TimeoutExpired:  # counted from what the monitor saw instead
                print(f"clidd-demo: the bag player did not finish in {play_timeout:.0f} s; "
                      "stopped it", file=sys.stderr)
            while time.monotonic() - monitor.last_output < IDLE_AFTER_PLAY:
                time.sleep(0.1)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            monitor.close()
            codes = [stop_node(p) for p in nodes]
    seconds = time.perf_counter() - start
    record = monitor.record
    if played is None:  # interrupted or the player failed: what the monitor saw published
        played = sum(f.image_at is not None for f in record.frames.values())
    print("summary" + (" (interrupted)" if interrupted else "") + ":")
    for line in summary(record, played, seconds):
        print("  " + line)
    for _, stamp0, stamp1, points0, points1 in sorted(record.pairs, key=lambda p: -p[0]):
        images = [getattr(record.frames.get(stamp), "image_msg", None)
                  for stamp in (stamp0, stamp1)]
        if all(msg is not None for msg in images):
            image0, image1 = (image_msg_to_extractor_input(msg) for msg in images)
            cv2.imwrite(str(out / "matches.png"), draw_matches(image0, image1, points0, points1))
            break
    print(f"wrote {out.resolve()}: features_matches/ (bag: {FEATURES}, {MATCHES}), "
          f"{'matches.png, ' if (out / 'matches.png').exists() else ''}extractor.log, "
          f"matcher.log; node exit codes {codes}")
    return 0 if any(f.keypoints is not None for f in record.frames.values()) else 1
