"""Utilities shared by the clidd_ros nodes: parameter tables, the newest-only worker,
latency statistics, /diagnostics and the ``main`` wrapper (``--help``, ``--ros-args``, signals).
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

# rclpy is imported lazily inside the functions that need it, so that ``--help`` stays fast and
# works without a DDS installation.


@dataclass(frozen=True)
class Param:
    """One declared parameter: default (which fixes the type), description and constraints.

    ``int_range``/``float_range`` become IntegerRange/FloatingPointRange in the descriptor, so
    rclpy rejects values outside them; ``choices`` are listed in the description and enforced
    by :func:`check_params` from the node's on-set callback (the core's own checks, e.g.
    ExtractorSettings.problem, cover the rest).
    """

    name: str
    default: Any
    description: str
    choices: tuple[str, ...] = ()
    int_range: tuple[int, int] | None = None
    float_range: tuple[float, float] | None = None
    read_only: bool = False

    def full_description(self) -> str:
        text = self.description
        if self.choices:
            text += f" One of: {', '.join(self.choices)}."
        if self.read_only:
            text += " Read-only: set it at start-up (--ros-args -p / --params-file)."
        return text

    def descriptor(self):
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

        descriptor = ParameterDescriptor(name=self.name, description=self.full_description(),
                                         read_only=self.read_only)
        if self.choices:
            descriptor.additional_constraints = f"one of {', '.join(self.choices)}"
        if self.int_range is not None:
            descriptor.integer_range = [IntegerRange(from_value=self.int_range[0],
                                                     to_value=self.int_range[1], step=1)]
        if self.float_range is not None:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=self.float_range[0], to_value=self.float_range[1], step=0.0)]
        return descriptor

    def problem(self, value) -> str | None:
        """Why ``value`` is not one of the choices, or None."""
        if self.choices and value not in self.choices:
            return f"{self.name}={value!r} is not one of {', '.join(self.choices)}"
        return None


def declare_params(node, params: Sequence[Param]) -> dict[str, Any]:
    """Declare every parameter (overrides from --ros-args apply) and return the values.

    A start-up value outside the choices raises ValueError: the node refuses to
    start instead of running with a setting it would reject at run time.
    """
    values = {}
    for param in params:
        values[param.name] = node.declare_parameter(param.name, param.default,
                                                    param.descriptor()).value
    problems = [p.problem(values[p.name]) for p in params]
    problems = [text for text in problems if text]
    if problems:
        raise ValueError("; ".join(problems))
    return values


def check_params(params: Sequence[Param], changes) -> str | None:
    """The reason to reject a list of rclpy Parameters (a value outside the choices), or None."""
    by_name = {p.name: p for p in params}
    for change in changes:
        spec = by_name.get(change.name)
        reason = spec.problem(change.value) if spec is not None else None
        if reason:
            return reason
    return None


def _yaml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "-.inf" if value < 0 else ".inf"
        return repr(value)
    if isinstance(value, str):
        return f'"{value}"'
    return str(value)


def usage(prog: str, summary: str, params: Sequence[Param], topics: Sequence[str]) -> str:
    lines = [f"usage: {prog} [--help] [--ros-args ...]", "", summary, "", "Topics:"]
    lines += [f"  {topic}" for topic in topics]
    lines += ["", "Parameters (--ros-args -p NAME:=VALUE, or --params-file FILE):"]
    for param in params:
        lines.append(f"  {param.name} (default {_yaml_scalar(param.default)})")
        lines.append(f"      {param.full_description()}")
    lines += ["", "Standard ROS arguments work: --ros-args -r image:=/camera/image_raw "
              "-r __ns:=/robot -p variant:=N64 --params-file config.yaml",
              "Exit status: 0 after SIGINT/SIGTERM or shutdown, 2 when the node cannot start "
              "(bad parameter, missing weights, unavailable device)."]
    return "\n".join(lines)


def qos_profile(depth: int, reliability: str):
    """Sensor-data style QoS (keep last ``depth``, volatile) with the chosen reliability."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, durability=DurabilityPolicy.VOLATILE,
        reliability=(ReliabilityPolicy.RELIABLE if reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT))


def logged_matches(node, topic: str, publisher: bool):
    """Event callbacks that log each change in how many peers ``topic`` is matched with.

    DDS matches the two ends of a topic separately: a recorder whose reader already has our
    writer may not be known to the writer yet, and what we publish meanwhile never reaches it.
    These lines, not the graph, say when a peer is connected in both directions.
    """
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks

    name = node.resolve_topic_name(topic)
    peer = "subscriber" if publisher else "publisher"

    def matched(status) -> None:
        if not status.current_count_change:
            return  # DDS also reports changes of the all-time total alone
        count = status.current_count
        node.get_logger().info(f"{name}: matched with {count} {peer}{'' if count == 1 else 's'}")

    return (PublisherEventCallbacks if publisher else SubscriptionEventCallbacks)(matched=matched)


QOS_PARAMS = (
    Param("qos_depth", 1, "Subscription history depth (keep last N). The default 1 with "
          "best_effort is ROS's sensor-data QoS.", int_range=(1, 1000), read_only=True),
    Param("qos_reliability", "best_effort", "Subscription reliability (a reliable "
          "subscription does not receive from best-effort publishers).",
          choices=("best_effort", "reliable"), read_only=True),
)

DIAGNOSTICS_PARAMS = (
    Param("diagnostics_period", 1.0, "Seconds between /diagnostics messages.",
          float_range=(0.1, 60.0), read_only=True),
)


class LatencyWindow:
    """The last ``size`` latencies (ms) with percentiles."""

    def __init__(self, size: int = 500):
        self._values: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, value_ms: float) -> None:
        with self._lock:
            self._values.append(value_ms)

    def percentiles(self, *qs: float) -> list[float]:
        with self._lock:
            values = np.asarray(self._values, dtype=np.float64)
        if values.size == 0:
            return [float("nan")] * len(qs)
        return [float(v) for v in np.percentile(values, qs)]


class Counters:
    """Thread-safe named counters."""

    def __init__(self, *names: str):
        self._values = dict.fromkeys(names, 0)
        self._lock = threading.Lock()

    def add(self, name: str, amount: int = 1) -> None:
        with self._lock:
            self._values[name] += amount

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class SequenceGaps:
    """Messages lost before they reached the node, from DDS publication sequence numbers.

    Assumes one publisher per topic (the usual camera driver): a jump forward counts the
    skipped numbers, a jump back (a restarted or second publisher) restarts the count.
    """

    def __init__(self):
        self._last: int | None = None

    def lost(self, message_info) -> int:
        number = (message_info or {}).get("publication_sequence_number")
        if not number:
            return 0
        gap = number - self._last - 1 if self._last is not None and number > self._last else 0
        self._last = number
        return gap


class NewestWorker:
    """Processes only the newest item on its own thread; what it overwrites is a drop, and so
    is an item still waiting at ``stop`` or handed over after it.

    ``put`` is what subscription callbacks call: O(1), never blocks on processing, so no
    queue can build up; ``process(item, received)`` runs on the worker thread, where
    ``received`` is the ``time.perf_counter()`` of the ``put``.

    The worker is also the one thread that runs a node's torch work (``call``): libgomp gives
    every thread that starts parallel work its own thread pool, and with a second pool (a
    model warmed up on the executor thread) on a 2-core machine it stops spinning between
    parallel regions, which made every later extraction ~1.8x slower (README, Benchmarks).
    """

    def __init__(self, process: Callable[[Any, float], None], on_drop: Callable[[], None],
                 on_error: Callable[[BaseException], None], name: str = "clidd-worker"):
        self._process = process
        self._on_drop = on_drop
        self._on_error = on_error
        self._slot: tuple[Any, float] | None = None
        self._jobs: deque[tuple[Callable[[], Any], Future]] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item) -> None:
        with self._cond:
            dropped = self._slot is not None or self._stop
            if not self._stop:
                self._slot = (item, time.perf_counter())
                self._cond.notify()
        if dropped:
            self._on_drop()
        # Release the GIL now, so the worker starts at once: otherwise the caller (an
        # executor thread) keeps it while it rebuilds its wait set, ~0.4 ms per frame.
        time.sleep(0)

    def call(self, function: Callable[[], Any]) -> Any:
        """``function()`` run on the worker thread after the frame in progress (frames wait
        meanwhile): its result, or its exception raised here. On the worker thread itself
        (from a frame's own processing) it runs at once."""
        if threading.current_thread() is self._thread:
            return function()
        future: Future = Future()
        with self._cond:
            if self._stop:
                raise RuntimeError(f"{self._thread.name} is stopped")
            self._jobs.append((function, future))
            self._cond.notify()
        return future.result()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._jobs and not self._stop:
                    self._cond.wait()
                if self._stop:
                    break
                job = self._jobs.popleft() if self._jobs else None
                if job is None:
                    item, received = self._slot
                    self._slot = None
            if job is not None:
                function, future = job
                try:
                    future.set_result(function())
                except BaseException as exc:  # raised again in the caller's thread
                    future.set_exception(exc)
                continue
            try:
                self._process(item, received)
            except Exception as exc:  # the worker must outlive any single frame
                self._on_error(exc)
        with self._cond:
            for _, future in self._jobs:
                future.set_exception(RuntimeError(f"{self._thread.name} stopped"))
            self._jobs.clear()

    def stop(self, timeout: float = 5.0) -> None:
        """Finish the item in progress (waiting up to ``timeout``); the one waiting is dropped."""
        with self._cond:
            self._stop = True
            pending, self._slot = self._slot, None
            self._cond.notify()
        if pending is not None:  # counted here, before the join, so a slow item cannot hide it
            self._on_drop()
        self._thread.join(timeout)


class Diagnostics:
    """Publishes one DiagnosticStatus on /diagnostics every ``period`` seconds.

    ``collect()`` returns (level, message, ordered key/values); the rate of ``rate_key``
    (a cumulative counter among the values) is added as ``rate_hz``.
    """

    def __init__(self, node, task: str, hardware_id: Callable[[], str],
                 collect: Callable[[], tuple[int, str, dict[str, Any]]], period: float,
                 rate_key: str):
        from diagnostic_msgs.msg import DiagnosticArray

        self._node = node
        self._name = f"{node.get_fully_qualified_name().lstrip('/')}: {task}"
        self._hardware_id = hardware_id
        self._collect = collect
        self._rate_key = rate_key
        self._last: tuple[float, int] | None = None
        self._publisher = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._timer = node.create_timer(period, self.publish)

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        level, message, values = self._collect()
        now = time.monotonic()
        count = int(values.get(self._rate_key, 0))
        rate = 0.0
        if self._last is not None and now > self._last[0]:
            rate = (count - self._last[1]) / (now - self._last[0])
        self._last = (now, count)
        values = {"rate_hz": round(rate, 2), **values}
        status = DiagnosticStatus(
            level=bytes([level]), name=self._name, message=message,
            hardware_id=self._hardware_id(),
            values=[KeyValue(key=key, value=_format(value)) for key, value in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._publisher.publish(array)


def _format(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3f}"
    return str(value)


class Health:
    """Counters, latency window and throttled warnings of one node, reported on /diagnostics.

    ``warn_on`` names the counters whose growth since the last report turns the status WARN.
    """

    def __init__(self, logger, counters: Sequence[str], warn_on: Sequence[str],
                 log_period: float = 2.0):
        self.counters = Counters(*counters, "dropped", "failed")
        self.latency = LatencyWindow()
        self._logger = logger
        self._warn_on = (*warn_on, "failed")
        self._log_period = log_period
        self._last_log = -math.inf
        self._reported = self.counters.snapshot()

    def warn(self, text: str) -> None:
        """A warning at most every ``log_period`` seconds (bad input can come at frame rate)."""
        now = time.monotonic()
        if now - self._last_log >= self._log_period:
            self._last_log = now
            self._logger.warning(text)

    def dropped(self) -> None:
        self.counters.add("dropped")

    def failed(self, exc: BaseException) -> None:
        self.counters.add("failed")
        self.warn(f"a frame failed ({type(exc).__name__}: {exc}); continuing with the next one")

    def report(self) -> tuple[int, str, dict[str, Any]]:
        """(level, message, values) for Diagnostics: latency percentiles and every counter."""
        counts = self.counters.snapshot()
        grew = [f"{key} +{counts[key] - self._reported[key]}" for key in self._warn_on
                if counts[key] > self._reported[key]]
        self._reported = counts
        p50, p99 = self.latency.percentiles(50, 99)
        message = "since last report: " + ", ".join(grew) if grew else "ok"
        return (1 if grew else 0), message, {"latency_p50_ms": p50, "latency_p99_ms": p99,
                                             **counts}


class StartupError(RuntimeError):
    """A node cannot start with the given parameters; main() prints it and exits 2."""


def run_node(args: Sequence[str] | None, prog: str, help_text: str,
             make_node: Callable[[Any], Any]) -> int:
    """The body of each node's ``main``: --help, rclpy.init(args), spin, clean shutdown."""
    args = list(sys.argv if args is None else args)
    ros_start = args.index("--ros-args") if "--ros-args" in args else len(args)
    if any(a in ("-h", "--help") for a in args[:ros_start]):
        print(help_text)
        return 0
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from ..runtime import shorten_gil_switch_interval, tune_allocator

    allocator = tune_allocator()  # before the network's first allocations
    gil = shorten_gil_switch_interval()
    rclpy.init(args=args)  # the default context: SIGINT/SIGTERM handlers shut it down
    context = rclpy.get_default_context()
    node = None
    try:
        try:
            node = make_node(context)
        except (StartupError, ValueError, ParameterException) as exc:
            print(f"{prog}: cannot start: {exc}", file=sys.stderr)
            return 2
        node.get_logger().info(f"{allocator}; {gil}")
        # One executor thread: the heavy work runs on NewestWorker threads, and rclpy's
        # MultiThreadedExecutor added 7 ms per frame here (p99 507 ms; README, Benchmarks,
        # `clidd-bench node`). A parameter change that loads weights holds the
        # executor for the load (made on the worker thread, between frames); images
        # meanwhile stay in DDS (keep last qos_depth) and the ones overwritten there are
        # counted in lost_in_transport.
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown()
        return 0
    finally:
        if node is not None:
            node.close()
            # stderr, not the node's logger: a signal has already shut rclpy (and /rosout) down
            counts = node.health.counters.snapshot()
            print(f"{prog}: stopped; counted " + ", ".join(
                f"{name} {value}" for name, value in counts.items()), file=sys.stderr)
            node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
