"""Utilities shared by the clidd_ros nodes: parameter tables, the newest-only worker,
latency statistics, /diagnostics, the node body and its two bases (plain rclpy ``Node``, or
``LifecycleNode`` with ``managed: true``), and the ``main`` wrapper (``--help``,
``--ros-args``, signals).
"""
from __future__ import annotations

import functools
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
    A parameter already declared (a managed node configured before) keeps its current value.
    """
    values = {}
    for param in params:
        if node.has_parameter(param.name):
            values[param.name] = node.get_parameter(param.name).value
            continue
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
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_yaml_scalar(item) for item in value) + "]"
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
              "(bad parameter or --params-file, missing weights, unavailable device)."]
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

MANAGED_PARAMS = (
    Param("managed", False, "Run as a lifecycle (managed) node: start unconfigured and wait "
          "for configure / activate on ~/change_state (README, Managed nodes); false = "
          "configure and activate at start-up.", read_only=True),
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
    ``received`` is the ``time.perf_counter()`` of the ``put``. ``pause`` (a managed node's
    deactivate) finishes the item in progress and drops what waits or comes until ``resume``.

    The worker is also the one thread that runs a node's torch work (``call``): libgomp gives
    every thread that starts parallel work its own thread pool, and with a second pool (a
    model warmed up on the executor thread) on a 2-core machine it stops spinning between
    parallel regions, which made every later extraction ~1.8x slower (README, Benchmarks).
    """

    def __init__(self, process: Callable[[Any, float], None], on_drop: Callable[[], None],
                 on_error: Callable[[BaseException], None], name: str = "clidd-worker",
                 drop_with_item: bool = False):
        """``drop_with_item``: ``on_drop(item)`` is called with the item dropped (a rig set,
        whose drop is counted per camera) instead of ``on_drop()``."""
        self._process = process
        self._on_drop = on_drop if drop_with_item else (lambda item: on_drop())
        self._on_error = on_error
        self._slot: tuple[Any, float] | None = None
        self._jobs: deque[tuple[Callable[[], Any], Future]] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._paused = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item) -> None:
        with self._cond:
            if self._stop or self._paused:
                dropped = (item,)
            else:
                dropped = (self._slot[0],) if self._slot is not None else ()
                self._slot = (item, time.perf_counter())
                self._cond.notify()
        if dropped:
            self._on_drop(dropped[0])
        # Release the GIL now, so the worker starts at once: otherwise the caller (an
        # executor thread) keeps it while it rebuilds its wait set, ~0.4 ms per frame.
        time.sleep(0)

    def call(self, function: Callable[[], Any], timeout: float | None = None) -> Any:
        """``function()`` run on the worker thread after the frame in progress (frames wait
        meanwhile): its result, or its exception raised here (TimeoutError after ``timeout``
        seconds). On the worker thread itself (from a frame's own processing) it runs at
        once."""
        if threading.current_thread() is self._thread:
            return function()
        future: Future = Future()
        with self._cond:
            if self._stop:
                raise RuntimeError(f"{self._thread.name} is stopped")
            self._jobs.append((function, future))
            self._cond.notify()
        return future.result(timeout)

    def pause(self, timeout: float = 5.0) -> None:
        """Take no items until ``resume``: the one waiting and those put meanwhile are drops;
        returns when the item in progress is done (waiting up to ``timeout``)."""
        with self._cond:
            self._paused = True
            pending, self._slot = self._slot, None
        if pending is not None:
            self._on_drop(pending[0])
        try:
            self.call(lambda: None, timeout)
        except (TimeoutError, RuntimeError):  # a stuck item, or already stopped
            pass

    def resume(self) -> None:
        with self._cond:
            self._paused = False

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
            self._on_drop(pending[0])
        self._thread.join(timeout)


class Diagnostics:
    """Publishes one DiagnosticStatus on /diagnostics every ``period`` seconds.

    ``collect()`` returns (level, message, ordered key/values); the rate of ``rate_key``
    (a cumulative counter among the values) is added as ``rate_hz``. ``parts()`` (a rig's
    cameras) returns more statuses for the same array, {suffix: (level, message, values)},
    named ``<node>: <task> <suffix>``, each with its own ``rate_hz``.
    """

    def __init__(self, node, task: str, hardware_id: Callable[[], str],
                 collect: Callable[[], tuple[int, str, dict[str, Any]]], period: float,
                 rate_key: str,
                 parts: Callable[[], dict[str, tuple[int, str, dict[str, Any]]]] | None = None):
        from diagnostic_msgs.msg import DiagnosticArray

        self._node = node
        self._name = f"{node.get_fully_qualified_name().lstrip('/')}: {task}"
        self._hardware_id = hardware_id
        self._collect = collect
        self._parts = parts
        self._rate_key = rate_key
        self._last: dict[str, tuple[float, int]] = {}
        self._publisher = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._timer = node.create_timer(period, self.publish)

    def _status(self, name: str, level: int, message: str, values: dict[str, Any]):
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        now = time.monotonic()
        count = int(values.get(self._rate_key, 0))
        rate = 0.0
        last = self._last.get(name)
        if last is not None and now > last[0]:
            rate = (count - last[1]) / (now - last[0])
        self._last[name] = (now, count)
        values = {"rate_hz": round(rate, 2), **values}
        return DiagnosticStatus(
            level=bytes([level]), name=name, message=message,
            hardware_id=self._hardware_id(),
            values=[KeyValue(key=key, value=_format(value)) for key, value in values.items()])

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        statuses = [self._status(self._name, *self._collect())]
        for suffix, report in (self._parts() if self._parts is not None else {}).items():
            statuses.append(self._status(f"{self._name} {suffix}", *report))
        array = DiagnosticArray(status=statuses)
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


class RigInput:
    """The input side of a camera-rig node body, shared by the extractor and the matcher:
    per-camera subscription callbacks (``_rig_callback(camera)``) file each message into the
    body's :class:`clidd_ros.rig.RigSync` and hand the sets that leave it to the worker; a
    timer calls ``_expire_sets``; ``_dropped_set`` is the worker's drop callback.

    The body provides ``health`` (the sets' counters: ``sets``, ``dropped``), ``_cameras``
    (camera -> Health with ``received``, ``lost_in_transport``, ``unsynced``), ``_gaps_of``
    (camera -> SequenceGaps), ``_sync``, ``_sync_lock`` and ``worker``.
    """

    def _rig_callback(self, camera: str):
        from ..pipeline import stamp_seconds

        def callback(msg, info) -> None:
            counters = self._cameras[camera].counters
            counters.add("received")
            lost = self._gaps_of[camera].lost(info)
            if lost:
                counters.add("lost_in_transport", lost)
            with self._sync_lock:
                left = self._sync.add(camera, stamp_seconds(msg.header), msg, time.monotonic())
            self._put_sets(left)
        return callback

    def _expire_sets(self) -> None:
        with self._sync_lock:
            left = self._sync.expire(time.monotonic())
        self._put_sets(left)

    def _put_sets(self, frame_sets) -> None:
        for frame_set in frame_sets:
            self.health.counters.add("sets")
            if not frame_set.complete:
                for camera in frame_set.frames:
                    self._cameras[camera].counters.add("unsynced")
            self.worker.put(frame_set)

    def _dropped_set(self, frame_set) -> None:
        self.health.dropped()
        for camera in frame_set.frames:
            self._cameras[camera].dropped()

    def _drain_sets(self) -> None:
        """At stop: the sets still waiting for cameras will never be processed (drops)."""
        with self._sync_lock:
            waiting = self._sync.drain()
        for frame_set in waiting:
            self._dropped_set(frame_set)

    def _rig_counted(self, parts: dict[str, Counters]) -> dict[str, int]:
        """The exit line: the sets' counters, then ``<part>.<counter>`` of each part."""
        counts = self.health.counters.snapshot()
        for name, counters in parts.items():
            counts.update({f"{name}.{key}": value for key, value in counters.snapshot().items()})
        return counts


class StartupError(RuntimeError):
    """A node cannot start with the given parameters; main() prints it and exits 2."""


class NodeBody:
    """What one node does, phase by phase; :func:`build_node` puts it on one of two bases.

    Unmanaged (the default) the node runs configure and activate in its constructor and
    refuses to start (StartupError) when they fail. With ``managed: true`` it is an rclpy
    ``LifecycleNode`` that starts unconfigured and runs each phase on its transition:

    * configure: declare the parameters (first time; afterwards their current values are
      read) and ``_load(values)``: build the core, torch work on the worker thread; a failure
      raises StartupError and leaves nothing behind, so the node stays unconfigured.
    * activate: ``_start(values)`` creates the publishers, subscriptions and timers; the ones
      it created are recorded and are all the node publishes and listens with.
    * deactivate: ``_stop()`` finishes the work in progress (what waits or arrives is dropped
      and counted), then the subscriptions, timers and publishers go.
    * cleanup: ``_unload()`` frees what ``_load`` built (the network, the worker thread).

    ``_on_set_parameters`` is called while unconfigured too: it then only checks the values,
    which the next configure applies. A body defines NODE_NAME and PARAMS; its attribute
    names must not collide with rclpy's ``Node``/``LifecycleNode`` ones.
    """

    NODE_NAME = ""
    PARAMS: Sequence[Param] = ()
    health: Health | None = None
    _body_values: dict[str, Any] | None = None  # the loaded configuration; None: unconfigured
    _body_entities: tuple[list, list, list] | None = None  # of the active state; None: inactive
    _body_callbacks = False

    def _load(self, values: dict[str, Any]) -> None:
        raise NotImplementedError

    def _start(self, values: dict[str, Any]) -> None:
        raise NotImplementedError

    def _stop(self) -> None:
        """The work in progress finishes here; new items are dropped (all entities still exist)."""

    def _unload(self) -> None:
        raise NotImplementedError

    def _on_set_parameters(self, changes):
        raise NotImplementedError

    @property
    def loaded(self) -> bool:
        return self._body_values is not None

    @property
    def active(self) -> bool:
        return self._body_entities is not None

    def configure_body(self) -> None:
        values = declare_params(self, self.PARAMS)
        if not self._body_callbacks:
            self._body_callbacks = True
            self.add_on_set_parameters_callback(self._on_set_parameters)
            after = getattr(self, "_after_set_parameters", None)
            if after is not None:
                self.add_post_set_parameters_callback(after)
        self._load(values)
        self._body_values = values

    def _entities(self) -> tuple[set, set, set]:
        return set(self.publishers), set(self.subscriptions), set(self.timers)

    def activate_body(self) -> None:
        """``_start``, recording what it created (also when it raises: deactivate_body then
        removes that again)."""
        before = self._entities()
        try:
            self._start(self._body_values)
        finally:
            self._body_entities = tuple(list(now - then) for now, then in
                                        zip(self._entities(), before, strict=True))

    def deactivate_body(self) -> None:
        publishers, subscriptions, timers = self._body_entities
        self._body_entities = None
        # The frame in progress may still read its message's buffer, which goes with its
        # subscription: finish it first (what arrives meanwhile is dropped, counted).
        self._stop()
        for subscription in subscriptions:
            self.destroy_subscription(subscription)
        for timer in timers:
            self.destroy_timer(timer)
        for publisher in publishers:
            self.destroy_publisher(publisher)

    def cleanup_body(self) -> None:
        self._body_values = None
        self._unload()

    def teardown_body(self) -> None:
        """Back to unconfigured from any state (exit, shutdown, error)."""
        if self.active:
            self.deactivate_body()
        if self.loaded:
            self.cleanup_body()

    def close(self) -> None:
        """run_node's and the tests' shutdown protocol: deactivate and clean up what is up."""
        self.teardown_body()

    def counted(self) -> dict[str, int]:
        """The counters of the exit line (a rig node adds its cameras' own)."""
        return self.health.counters.snapshot()

    def _frame_failed(self, exc: BaseException) -> None:
        """A worker's error callback: an item cut off by shutdown (a variant timing
        interrupted, a publisher whose context is gone) is a drop, counted without a warning;
        anything else is a failure."""
        if self.context.ok():
            self.health.failed(exc)
        else:
            self.health.dropped()


@functools.cache
def _bases() -> tuple[type, type]:
    """(unmanaged, managed) node bases, made on first use (rclpy is imported lazily)."""
    from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
    from rclpy.node import Node
    from rclpy.task import Future as RclpyFuture

    class UnmanagedNode(Node):
        finished = None  # run_node spins until SIGINT/SIGTERM

        def __init__(self, context=None, **kwargs):
            super().__init__(self.NODE_NAME, context=context, **kwargs)
            self.configure_body()
            self.activate_body()

    class ManagedNode(LifecycleNode):
        def __init__(self, context=None, **kwargs):
            super().__init__(self.NODE_NAME, context=context, **kwargs)
            self.finished = RclpyFuture()  # done after the shutdown transition: run_node returns
            self.get_logger().info("managed: unconfigured, waiting for the configure "
                                   "transition on ~/change_state")

        def _transition(self, name: str, step: Callable[[], None], on_failure=None):
            try:
                step()
            except Exception as exc:  # the reason is logged: ChangeState only says failed
                if on_failure is not None:
                    on_failure()
                self.get_logger().error(f"{name} failed: {exc}")
                return TransitionCallbackReturn.FAILURE
            self.get_logger().info(f"{name}: done")
            return TransitionCallbackReturn.SUCCESS

        def on_configure(self, state):
            return self._transition("configure", self.configure_body)

        def on_activate(self, state):
            return self._transition("activate", self.activate_body, self.deactivate_body)

        def on_deactivate(self, state):
            return self._transition("deactivate", self.deactivate_body)

        def on_cleanup(self, state):
            return self._transition("cleanup", self.cleanup_body)

        def on_shutdown(self, state):
            result = self._transition("shutdown", self.teardown_body)
            self.finished.set_result(True)
            return result

        def on_error(self, state):
            return self._transition("error processing", self.teardown_body)

    return UnmanagedNode, ManagedNode


def managed_requested(node_name: str, context, kwargs: dict[str, Any]) -> bool:
    """The ``managed`` parameter, read before the node exists (it chooses the node's base):
    from a short-lived node of the same name and arguments, so --ros-args -p,
    --params-file and parameter_overrides count as they will for the node itself."""
    from rclpy.node import Node

    probe = Node(node_name, context=context, **{**kwargs, "start_parameter_services": False,
                                                "enable_rosout": False})
    try:
        (param,) = MANAGED_PARAMS
        return bool(probe.declare_parameter(param.name, param.default,
                                            param.descriptor()).value)
    finally:
        probe.destroy_node()


def build_node(body: type, context=None, body_kwargs: dict[str, Any] | None = None,
               **kwargs):
    """``body`` (a NodeBody) as an rclpy node in ``context``: a LifecycleNode when its
    ``managed`` parameter is true, else a Node configured and activated at once. ``kwargs``
    go to rclpy's Node, ``body_kwargs`` to the body alone."""
    base = _bases()[managed_requested(body.NODE_NAME, context, kwargs)]
    node_class = type(body.__name__, (body, base), {
        "__doc__": body.__doc__, "__module__": body.__module__, "__qualname__": body.__name__})
    return node_class(context=context, **(body_kwargs or {}), **kwargs)


EXIT_GRACE_S = 5.0  # after the exit line: the most DDS may take to tear down


class _StopWhileStarting(BaseException):
    """SIGINT/SIGTERM came while the node was being made (a warm-up can take seconds); a
    BaseException, as KeyboardInterrupt, so that no ``except Exception`` on the way keeps it."""


class _Signals:
    """SIGINT and SIGTERM while a node runs.

    Installed before ``rclpy.init``, whose own handlers (which shut the context down and wake
    the executor) then chain to this one. It records the signal and raises nothing, so a
    signal cannot cut the clean-up short, except while the node is being made: there it
    raises :class:`_StopWhileStarting`, so that a warm-up in progress does not hold the exit.
    """

    def __init__(self):
        import signal

        self.received: str | None = None
        self.starting = False
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, self._handle)

    def _handle(self, number, frame) -> None:
        import signal

        self.received = signal.Signals(number).name
        if self.starting:
            self.starting = False
            raise _StopWhileStarting


def params_file_problem(args: Sequence[str]) -> str | None:
    """Why a ``--params-file`` among the ROS arguments cannot be read or is not YAML, or None.
    Checked before rcl, which logs its own error line and then only fails to initialise."""
    from pathlib import Path

    import yaml

    ros_args = list(args[args.index("--ros-args"):]) if "--ros-args" in args else []
    for flag, name in zip(ros_args, ros_args[1:]):
        if flag != "--params-file":
            continue
        path = Path(name)
        if not path.exists():
            return f"--params-file {name}: no such file"
        if path.is_dir():
            return f"--params-file {name}: is a directory, not a parameters file"
        try:
            with path.open("rb") as handle:
                yaml.safe_load(handle)
        except OSError as exc:
            return f"--params-file {name}: cannot be read ({exc.strerror})"
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            return f"--params-file {name}: not valid YAML{where} ({what})"
    return None


def rcl_reason(exc: BaseException) -> str:
    """rcl's error text as one line: no source locations, a params file named as such."""
    import re

    text = re.sub(r", at \S+:\d+", "", str(exc)).replace("failed to initialize rcl: ", "")
    parsed = re.match(r"Couldn't parse params file: '--params-file (.+?)'\. Error: (.+)", text)
    if parsed:
        return (f"--params-file {parsed.group(1)}: not a valid parameters file "
                f"({parsed.group(2).strip()})")
    return " ".join(text.split())


def run_node(args: Sequence[str] | None, prog: str, help_text: str,
             make_node: Callable[[Any], Any]) -> int:
    """The body of each node's ``main``: --help, rclpy.init(args), spin, clean shutdown.

    Once rclpy is up the process ends with ``os._exit``: after the exit line DDS gets
    EXIT_GRACE_S to tear down (Fast DDS has been seen spinning forever in
    destroy_participant), so a node always exits, with its status.
    """
    args = list(sys.argv if args is None else args)
    ros_start = args.index("--ros-args") if "--ros-args" in args else len(args)
    if any(a in ("-h", "--help") for a in args[:ros_start]):
        print(help_text)
        return 0
    problem = params_file_problem(args)
    if problem:
        print(f"{prog}: cannot start: {problem}", file=sys.stderr)
        return 2
    import rclpy
    import rclpy.logging
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation

    from ..runtime import shorten_gil_switch_interval, tune_allocator

    allocator = tune_allocator()  # before the network's first allocations
    gil = shorten_gil_switch_interval()
    signals = _Signals()
    # rcl logs its own line before it fails on bad arguments; the one line below says it all.
    # (A --log-level for rcl among the arguments replaces this level.)
    rclpy.logging.set_logger_level("rcl", rclpy.logging.LoggingSeverity.FATAL)
    try:
        rclpy.init(args=args)  # the default context: SIGINT/SIGTERM handlers shut it down
    except rclpy_implementation.RCLError as exc:  # bad ROS arguments or parameter files
        print(f"{prog}: cannot start: {rcl_reason(exc)}", file=sys.stderr)
        return 2
    if rclpy.logging.get_logger_level("rcl") == rclpy.logging.LoggingSeverity.FATAL:
        rclpy.logging.set_logger_level("rcl", rclpy.logging.LoggingSeverity.UNSET)
    context = rclpy.get_default_context()
    node = None
    code = 0
    try:
        try:
            signals.starting = True
            node = make_node(context)
            signals.starting = False
        except _StopWhileStarting:
            print(f"{prog}: stopped by {signals.received} while starting", file=sys.stderr)
            return _end_process(code, prog, context, None)
        except (StartupError, ValueError, ParameterException,
                rclpy_implementation.RCLError) as exc:
            signals.starting = False
            if signals.received:  # a warm-up cut short by the signal is no start-up error
                print(f"{prog}: stopped by {signals.received} while starting", file=sys.stderr)
            else:
                code = 2
                print(f"{prog}: cannot start: {rcl_reason(exc)}", file=sys.stderr)
            return _end_process(code, prog, context, None)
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
            if node.finished is None:
                executor.spin()
            else:  # managed: until the shutdown transition (its reply is sent first)
                executor.spin_until_future_complete(node.finished)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except rclpy_implementation.RCLError:
            if context.ok():
                raise
            # a signal shut the context down while the executor was making its wait set
        finally:
            executor.shutdown()
        node.close()
        # stderr, not the node's logger: a signal has already shut rclpy (and /rosout) down
        if node.health is None:  # a managed node never configured
            print(f"{prog}: stopped; never configured", file=sys.stderr)
        else:
            counts = node.counted()
            print(f"{prog}: stopped; counted " + ", ".join(
                f"{name} {value}" for name, value in counts.items()), file=sys.stderr)
        return _end_process(code, prog, context, node)
    except BaseException:  # a bug: its traceback, then the same bounded exit
        import traceback

        traceback.print_exc()
        return _end_process(1, prog, context, node)


def _end_process(code: int, prog: str, context, node) -> int:
    """Destroy ``node`` and ``context`` on a helper thread, wait for it at most EXIT_GRACE_S,
    then end the process with ``code`` (``os._exit``: interpreter shutdown would tear DDS down
    once more, without a bound)."""
    import os

    def teardown() -> None:
        import rclpy

        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        context.destroy()

    helper = threading.Thread(target=teardown, name="clidd-exit", daemon=True)
    helper.start()
    helper.join(EXIT_GRACE_S)
    if helper.is_alive():
        print(f"{prog}: DDS did not shut down within {EXIT_GRACE_S:g} s; exiting anyway",
              file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
