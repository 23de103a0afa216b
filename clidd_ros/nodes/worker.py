"""The newest-only worker thread a node does its heavy work on, and the counters and latency
window it reports from."""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import numpy as np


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
    parallel regions, which made every later extraction ~1.8x slower (docs/benchmarks.md).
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
