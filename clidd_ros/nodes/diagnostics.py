"""A node's /diagnostics: the periodic publisher (:class:`Diagnostics`) and the counters and
warnings it reports (:class:`Health`)."""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

from .worker import Counters, LatencyWindow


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
