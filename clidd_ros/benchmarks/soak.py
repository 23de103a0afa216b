"""`clidd-bench soak`: extractor + matcher processes fed at a fixed rate for a long run.

Phases (each prints its figures; ``--out`` also gets soak.md and soak_latency.csv):

1. soak: ``--seconds`` at ``--rate`` Hz of ``--width``x``--height`` images, after
   ``--warmup`` seconds. Frames in/out, drops, image->features latency p50/p99/max per
   ``--window`` seconds, matches, RSS of both processes after warm-up and at the end.
2. burst: ``--burst-factor`` x the rate the extractor sustained in the soak, for
   ``--burst-seconds``, then ``--rate`` again for 3 s: the latency of the frames processed
   during the burst (newest-only: never a queue) and when, after the burst, latency is last
   beyond the soak's max.
3. subscribers: ``--segment-seconds`` at ``--rate`` without, then with ``--subscribers``
   extra subscribers and one slow one (its callback sleeps ``--slow-delay`` s) on
   ``features``, in another process: the extractor's processing rate in both.

Bars (exit 1 when one fails): RSS growth after warm-up < 5 % (both processes); soak
latency p99 < 2 x p50; every frame accounted for in the extractor's /diagnostics
(received + lost_in_transport = sent, processed + dropped + malformed + failed = received,
features received = processed); frames processed during the burst < 2 x the soak's p99
old; latency back within the soak's range within 1 s of the burst; the extractor's rate
with the extra subscribers >= 90 % of its rate alone; both nodes exit 0 on SIGINT.
"""
from __future__ import annotations

import multiprocessing
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..timing import wait_until
from .measure import bullets, run_header, write_report
from .node import (
    _image,
    _Probe,
    _spin,
    _weights,
    add_pipeline_arguments,
    extractor_command,
)

RSS_GROWTH_BAR = 0.05
RECOVERY_BAR_S = 1.0
SUBSCRIBER_RATE_BAR = 0.9


def add_arguments(parser) -> None:
    add_pipeline_arguments(parser)
    parser.add_argument("--rate", type=float, default=30.0, help="input rate (Hz)")
    parser.add_argument("--seconds", type=float, default=60.0, help="length of the soak")
    parser.add_argument("--warmup", type=float, default=10.0,
                        help="seconds at --rate before the soak (RSS reference after it)")
    parser.add_argument("--window", type=float, default=10.0,
                        help="latency statistics per this many seconds")
    parser.add_argument("--burst-factor", type=float, default=10.0)
    parser.add_argument("--burst-seconds", type=float, default=5.0)
    parser.add_argument("--segment-seconds", type=float, default=15.0,
                        help="length of each subscribers segment")
    parser.add_argument("--subscribers", type=int, default=8)
    parser.add_argument("--slow-delay", type=float, default=0.5)


@dataclass
class _Run:
    """What the probe saw: send times and arrivals by frame index (the stamp's nanosec)."""

    sent: dict[int, float] = field(default_factory=dict)
    next_index: int = 1

    def latencies_ms(self, arrivals: dict[int, float], first: int, last: int) -> np.ndarray:
        return np.array([(arrivals[i] - self.sent[i]) * 1e3 for i in range(first, last)
                         if i in arrivals and i in self.sent])


class _SoakProbe(_Probe):
    """bench_node's probe plus matches arrivals and every /diagnostics report, timed."""

    def __init__(self, context):
        super().__init__(context)
        from sensor_msgs.msg import PointCloud2

        self.matches: dict[int, float] = {}
        self.reports: dict[str, list[tuple[float, dict[str, str]]]] = {"extractor": [],
                                                                      "matcher": []}
        self.node.create_subscription(PointCloud2, "matches", self._on_matches, 100)

    def _on_matches(self, msg) -> None:
        self.matches[msg.header.stamp.nanosec] = time.perf_counter()

    def _on_diagnostics(self, msg) -> None:
        super()._on_diagnostics(msg)
        for status in msg.status:
            task = status.name.rsplit(": ", 1)[-1]
            if task in self.reports:
                self.reports[task].append((time.perf_counter(),
                                           {kv.key: kv.value for kv in status.values}))

    def report_after(self, task: str, moment: float, timeout: float = 10.0) -> dict[str, str]:
        """The first /diagnostics values of ``task`` published after ``moment``."""
        if not wait_until(lambda: self.reports[task] and self.reports[task][-1][0] > moment,
                     timeout):
            raise RuntimeError(f"no /diagnostics from the {task} for {timeout:.0f} s")
        return next(values for t, values in self.reports[task] if t > moment)


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for process {pid}")


def _send(probe, run: _Run, image, rate: float, seconds: float, on_tick=None) -> tuple[int, int]:
    """Publish at ``rate`` Hz for ``seconds``; (first, end) frame indices sent."""
    first = run.next_index
    count = max(1, int(round(rate * seconds)))
    start = time.perf_counter()
    next_tick = start + 1.0
    for k in range(count):
        delay = start + k / rate - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        msg = probe.message(image, run.next_index)
        run.sent[run.next_index] = time.perf_counter()
        probe.publisher.publish(msg)
        run.next_index += 1
        if on_tick is not None and time.perf_counter() >= next_tick:
            on_tick()
            next_tick += 1.0
    return first, run.next_index


def _delta(after: dict[str, str], before: dict[str, str], key: str) -> int:
    return int(after.get(key, 0)) - int(before.get(key, 0))


def _subscribers_main(count: int, delay: float, stop) -> None:
    """Child process: ``count`` subscribers on ``features`` and one whose callback sleeps
    (on its own node and executor thread, so it slows only itself, like a slow remote)."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    context = rclpy.Context()
    rclpy.init(context=context)  # ROS_DOMAIN_ID from the environment, as the nodes
    fast = rclpy.create_node("clidd_bench_subscribers", context=context)
    for _ in range(count):
        fast.create_subscription(PointCloud2, "features", lambda msg: None, 10)
    slow = rclpy.create_node("clidd_bench_slow_subscriber", context=context)
    slow.create_subscription(PointCloud2, "features", lambda msg: time.sleep(delay), 10)
    executors = [SingleThreadedExecutor(context=context) for _ in range(2)]
    for executor, node in zip(executors, (fast, slow), strict=True):
        executor.add_node(node)

    def spin(executor) -> None:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.1)

    slow_thread = threading.Thread(target=spin, args=(executors[1],), daemon=True)
    slow_thread.start()
    spin(executors[0])
    slow_thread.join()
    for executor in executors:
        executor.shutdown()
    rclpy.shutdown(context=context)


def _rate_between(reports, start: float, end: float) -> float:
    """Frames processed per second between two moments, from the extractor's reports."""
    inside = [(t, int(v["processed"])) for t, v in reports if start <= t <= end]
    if len(inside) < 2 or inside[-1][0] <= inside[0][0]:
        raise RuntimeError("too few /diagnostics reports to measure a rate; lengthen "
                           "--segment-seconds")
    return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])


def _start_nodes(args, weights: str) -> list[subprocess.Popen]:
    extractor = extractor_command(args, weights)
    matcher = [sys.executable, "-m", "clidd_ros.nodes.matcher_node", "--ros-args",
               "-p", "diagnostics_period:=0.5"]
    return [subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
            for command in (extractor, matcher)]


def _stop_nodes(nodes: list[subprocess.Popen]) -> list[int]:
    codes = []
    for node in nodes:
        node.send_signal(signal.SIGINT)
        try:
            codes.append(node.wait(20))
        except subprocess.TimeoutExpired:
            node.kill()
            codes.append(node.wait())
    return codes


def _percentiles(values: np.ndarray) -> tuple[float, float, float]:
    if values.size == 0:
        return float("nan"), float("nan"), float("nan")
    return (float(np.percentile(values, 50)), float(np.percentile(values, 99)),
            float(values.max()))


class _Bench:
    """The three phases over one pair of node processes and one probe."""

    def __init__(self, args, probe: _SoakProbe, pids: dict[str, int]):
        self.args, self.probe, self.pids = args, probe, pids
        self.image = _image(args)
        self.run = _Run()
        self.lines: list[str] = []
        self.bars: dict[str, bool] = {}
        self.csv = ["window_start_s,frames_out,p50_ms,p99_ms,max_ms"]

    def say(self, text: str) -> None:
        self.lines.append(text)
        print(text, flush=True)

    def send(self, rate: float, seconds: float, on_tick=None) -> tuple[int, int]:
        return _send(self.probe, self.run, self.image, rate, seconds, on_tick)

    def rss(self) -> dict[str, int]:
        return {name: _rss_kib(pid) for name, pid in self.pids.items()}

    def warm_up(self) -> dict[str, int]:
        """First frame through (model loaded, DDS matched), then --warmup s at the rate."""
        if not wait_until(lambda: self.probe.publisher.get_subscription_count() > 0, 120):
            raise RuntimeError("the extractor process never subscribed")
        started = time.perf_counter()
        while not self.probe.arrivals:
            if time.perf_counter() - started > 120:
                raise RuntimeError("the extractor never answered")
            self.send(1.0, 1.0)
        rss_start = self.rss()
        self.send(self.args.rate, self.args.warmup)
        return rss_start

    def soak(self, rss_start: dict[str, int]) -> tuple[float, float, float, float]:
        """Phase 1; (p50, p99, max latency in ms, sustained features rate in Hz)."""
        args, probe, run = self.args, self.probe, self.run
        time.sleep(1.5)  # idle: the reports below bracket the soak exactly
        before = {task: probe.report_after(task, time.perf_counter()) for task in probe.reports}
        rss_warm = self.rss()
        peaks = dict(rss_warm)
        soak_start = time.perf_counter()

        def sample_rss() -> None:
            for name, value in self.rss().items():
                peaks[name] = max(peaks[name], value)

        first, end = self.send(args.rate, args.seconds, on_tick=sample_rss)
        seconds = time.perf_counter() - soak_start
        time.sleep(2.0)
        self.send(1.0, 1.0)  # one more frame, so that losses at the very end show as gaps
        time.sleep(1.5)
        after = {task: probe.report_after(task, time.perf_counter()) for task in before}
        rss_end = self.rss()
        sent = run.next_index - first
        ext = {key: _delta(after["extractor"], before["extractor"], key) for key in
               ("received", "processed", "dropped", "lost_in_transport", "malformed", "failed")}
        out = sum(1 for i in probe.arrivals if first <= i < run.next_index)  # + closing
        soak_out = sum(1 for i in probe.arrivals if first <= i < end)
        matched = sum(1 for i in probe.matches if first <= i < end)
        self.say(f"soak {seconds:.1f} s: {end - first} frames in ({(end - first) / seconds:.1f} "
                 f"Hz), {soak_out} features out ({soak_out / seconds:.2f} Hz), {matched} "
                 f"matches out (then 1 closing frame); extractor /diagnostics deltas (closing "
                 f"frame included): {ext}; matcher: "
                 f"matched {_delta(after['matcher'], before['matcher'], 'matched')}, dropped "
                 f"{_delta(after['matcher'], before['matcher'], 'dropped')}")
        for start_s in np.arange(0.0, args.seconds, args.window):
            window = [i for i in range(first, end)
                      if start_s <= run.sent[i] - soak_start < start_s + args.window]
            if not window:
                continue
            p50, p99, worst = _percentiles(run.latencies_ms(probe.arrivals, window[0],
                                                            window[-1] + 1))
            frames = sum(1 for i in window if i in probe.arrivals)
            self.csv.append(f"{start_s:.0f},{frames},{p50:.1f},{p99:.1f},{worst:.1f}")
            self.say(f"  t={start_s:4.0f}-{start_s + args.window:.0f} s: {frames} frames out, "
                     f"latency p50 {p50:.0f} ms, p99 {p99:.0f} ms, max {worst:.0f} ms")
        p50, p99, worst = _percentiles(run.latencies_ms(probe.arrivals, first, end))
        matches_p50 = _percentiles(run.latencies_ms(probe.matches, first, end))[0]
        self.say(f"  whole soak: image->features latency p50 {p50:.0f} ms, p99 {p99:.0f} ms, "
                 f"max {worst:.0f} ms; image->matches p50 {matches_p50:.0f} ms")
        for name in self.pids:
            growth = (rss_end[name] - rss_warm[name]) / rss_warm[name]
            self.say(f"  RSS {name}: start {rss_start[name] / 1024:.0f} MiB, after warm-up "
                     f"{rss_warm[name] / 1024:.0f} MiB, end {rss_end[name] / 1024:.0f} MiB "
                     f"({growth:+.1%}), peak {peaks[name] / 1024:.0f} MiB")
            self.bars[f"RSS growth of the {name} after warm-up < 5 %"] = growth < RSS_GROWTH_BAR
        self.bars["latency p99 < 2 x p50"] = bool(p99 < 2 * p50)
        self.bars["every frame accounted for in /diagnostics"] = (
            ext["received"] + ext["lost_in_transport"] == sent
            and ext["processed"] + ext["dropped"] + ext["malformed"] + ext["failed"]
            == ext["received"] and out == ext["processed"])
        return p50, p99, worst, soak_out / seconds

    def burst(self, p99: float, worst: float, sustained: float) -> None:
        """Phase 2: burst_factor x the sustained rate, then the normal rate for 3 s."""
        args, probe, run = self.args, self.probe, self.run
        burst_rate = args.burst_factor * max(sustained, 1.0)
        start = time.perf_counter()
        b_first, b_end = self.send(burst_rate, args.burst_seconds)
        burst_end = time.perf_counter()
        a_first, a_end = self.send(args.rate, 3.0)
        time.sleep(1.0)
        ages = [(probe.arrivals[i] - run.sent[i]) * 1e3 for i in range(b_first, b_end)
                if i in probe.arrivals]
        late = [i for i in range(a_first, a_end)
                if i in probe.arrivals and (probe.arrivals[i] - run.sent[i]) * 1e3 > worst]
        recovery = run.sent[late[-1]] - burst_end if late else 0.0
        self.say(f"burst {burst_rate:.0f} Hz ({args.burst_factor:g} x the {sustained:.2f} Hz "
                 f"sustained) for {burst_end - start:.1f} s: {b_end - b_first} frames in, "
                 f"{len(ages)} processed, their latency p50 "
                 f"{np.median(ages) if ages else float('nan'):.0f} ms, max "
                 f"{max(ages) if ages else float('nan'):.0f} ms; after it, latency beyond the "
                 f"soak's max ({worst:.0f} ms) until {recovery:.2f} s after the burst")
        self.bars["burst: processed frames are fresh (max latency < 2 x soak p99)"] = bool(
            ages) and max(ages) < 2 * p99
        self.bars["burst: latency back within the soak's range within 1 s"] = (
            recovery <= RECOVERY_BAR_S)

    def subscribers(self) -> None:
        """Phase 3: the extractor's rate without and with extra / slow subscribers."""
        args, probe = self.args, self.probe
        start = time.perf_counter()
        self.send(args.rate, args.segment_seconds)
        alone = _rate_between(probe.reports["extractor"], start, time.perf_counter())
        present = probe.node.count_subscribers("/features")
        spawn = multiprocessing.get_context("spawn")
        stop = spawn.Event()
        child = spawn.Process(target=_subscribers_main,
                              args=(args.subscribers, args.slow_delay, stop))
        child.start()
        try:
            if not wait_until(lambda: probe.node.count_subscribers("/features")
                         >= present + args.subscribers + 1, 60):
                raise RuntimeError("the extra subscribers never appeared")
            self.send(args.rate, 2.0)  # matched and flowing
            start = time.perf_counter()
            self.send(args.rate, args.segment_seconds)
            crowded = _rate_between(probe.reports["extractor"], start, time.perf_counter())
        finally:
            stop.set()
            child.join(20)
            if child.is_alive():
                child.kill()
        self.say(f"subscribers: extractor processed {alone:.2f} Hz alone, {crowded:.2f} Hz "
                 f"with {args.subscribers} more subscribers and one sleeping "
                 f"{args.slow_delay:g} s per message on features ({crowded / alone:.0%})")
        self.bars["subscribers: extractor rate >= 90 % of its rate alone"] = (
            crowded >= SUBSCRIBER_RATE_BAR * alone)


def run(args) -> int:
    import rclpy

    header = run_header()  # the load before we add any
    weights = _weights(args)
    source = "random weights" if weights == "random" else f"weights {weights or 'shipped'}"
    title = (f"soak: {args.width}x{args.height} at {args.rate:g} Hz, {args.variant} ({source}), "
             f"{args.keypoints} keypoints, {args.device}/{args.backend}")
    print(title, flush=True)
    nodes = _start_nodes(args, weights)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        probe = _SoakProbe(context)
        executor = _spin(context, probe.node)
        bench = _Bench(args, probe, {"extractor": nodes[0].pid, "matcher": nodes[1].pid})
        rss_start = bench.warm_up()
        p50, p99, worst, sustained = bench.soak(rss_start)
        bench.burst(p99, worst, sustained)
        bench.subscribers()
        executor.shutdown()
    finally:
        rclpy.shutdown(context=context)
        codes = _stop_nodes(nodes)
    bench.say(f"nodes stopped with SIGINT: exit codes extractor {codes[0]}, matcher {codes[1]}")
    bench.bars["nodes exit 0 on SIGINT"] = codes == [0, 0]
    for name, held in bench.bars.items():
        bench.say(f"  [{'held' if held else 'FAILED'}] {name}")
    if args.out:
        folder = Path(args.out)
        write_report(folder / "soak.md", "clidd-bench soak", header,
                     bullets([title, *bench.lines]))
        (folder / "soak_latency.csv").write_text("\n".join(bench.csv) + "\n")
    return 0 if all(bench.bars.values()) else 1
