"""``backend: auto`` on the CPU: the fastest of torch and the installed engines, per network size.

The Extractor asks :func:`decide` on the first frame of each network size. It times every
candidate (``torch``, then each installed engine) on that frame itself, with the extractor's
own network and settings: one untimed warm-up call per candidate (an engine opens its graphs
there, exporting them into the engine cache when missing), then rounds of one call per
candidate, interleaved so that load from other processes falls on all of them alike, for
``ROUNDS`` rounds or until ``TIME_LIMIT_S`` has passed (at least ``MIN_ROUNDS``). The fastest
median wins; torch keeps a tie within ``TIE_MARGIN`` (it is the reference).

The timings are cached per machine, variant, network size, input kind, keypoint settings,
threads and package versions in ``backend_timings.json`` beside ``variant: auto``'s cache, so a
restart decides without timing (the chosen engine's graphs still come from the engine cache).

``$CLIDD_CPU_BACKEND`` (torch, onnxruntime or openvino) pins what auto means on the CPU without
timing: for a fleet of identical machines, or to keep a process on the reference path.
Without an engine installed auto is torch, with a warning naming ``pip install .[engines]``.
"""
from __future__ import annotations

import logging
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

from ..timing import Clock, percentile, read_json_cache, user_cache_dir, write_json_cache
from . import ENGINES, INSTALL_HINT, installed_engines

PIN_ENV = "CLIDD_CPU_BACKEND"
CACHE_ENV = "CLIDD_BACKEND_CACHE"
CACHE_VERSION = 1
ROUNDS = 10
MIN_ROUNDS = 3
TIME_LIMIT_S = 5.0
TIE_MARGIN = 0.02  # an engine must be 2 % faster than torch to replace the reference

log = logging.getLogger("clidd_ros.backend")


@dataclass
class BackendTiming:
    backend: str
    p50_ms: float
    p90_ms: float
    runs: int
    cached: bool = False


@dataclass
class BackendDecision:
    """What ``backend: auto`` chose for one network size, and from what."""

    backend: str
    net_size: tuple[int, int]
    reason: str
    table: list[BackendTiming] = field(default_factory=list)
    key: str = ""
    elapsed_s: float = 0.0

    def table_lines(self) -> list[str]:
        height, width = self.net_size
        lines = [f"backend auto at {width}x{height}: {self.reason}"]
        if self.table:
            lines.append(f"  {'backend':<12}{'p50 ms':>9}{'p90 ms':>9}{'runs':>6}  source")
            for row in self.table:
                mark = "  <- chosen" if row.backend == self.backend else ""
                lines.append(f"  {row.backend:<12}{row.p50_ms:>9.2f}{row.p90_ms:>9.2f}"
                             f"{row.runs:>6}  {'cache' if row.cached else 'timed'}{mark}")
        return lines

    def as_dict(self) -> dict:
        return asdict(self)


def pinned() -> str | None:
    """The backend ``$CLIDD_CPU_BACKEND`` pins auto to on the CPU (ValueError when invalid)."""
    value = os.environ.get(PIN_ENV, "").strip()
    if not value:
        return None
    if value not in ("torch", *ENGINES):
        raise ValueError(f"${PIN_ENV} must be torch, onnxruntime or openvino, got {value!r}")
    return value


def candidates() -> tuple[str, ...]:
    return ("torch", *installed_engines())


def cache_file() -> Path:
    """``$CLIDD_BACKEND_CACHE``, else ``backend_timings.json`` in the user cache folder."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return user_cache_dir() / "backend_timings.json"


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "none"


def cache_key(variant: str, net_size: tuple[int, int], input_kind: str, max_keypoints: int,
              nms_radius: int, subpixel: bool, threads: int) -> str:
    height, width = net_size
    hardware = f"{platform.processor() or platform.machine()} x{os.cpu_count()}"
    versions = ",".join(f"{name}{_version(name)}" for name in ("torch", *ENGINES))
    return (f"{platform.node() or 'host'}/{hardware}/{variant}/{height}x{width}/{input_kind}/"
            f"kp{max_keypoints}/nms{nms_radius}/sub{int(subpixel)}/t{threads}/{versions}")


def choose(table: Sequence[BackendTiming]) -> tuple[str, str]:
    """(backend, reason): the fastest median; torch unless an engine beats it by TIE_MARGIN."""
    by_name = {row.backend: row for row in table}
    fastest = min(table, key=lambda row: row.p50_ms)
    torch_row = by_name.get("torch")
    if torch_row is not None and fastest.p50_ms > torch_row.p50_ms * (1 - TIE_MARGIN):
        fastest = torch_row
    others = ", ".join(f"{row.backend} {row.p50_ms:.2f}" for row in table
                       if row is not fastest)
    return fastest.backend, (f"chose {fastest.backend} (p50 {fastest.p50_ms:.2f} ms; "
                             f"{others} ms)")


def time_interleaved(calls: dict[str, Callable[[], object]], *, rounds: int = ROUNDS,
                     min_rounds: int = MIN_ROUNDS, time_limit_s: float = TIME_LIMIT_S,
                     clock: Clock = time.perf_counter) -> list[BackendTiming]:
    """One warm-up call each, then rounds of one timed call per backend (see module doc)."""
    for call in calls.values():
        call()
    latencies: dict[str, list[float]] = {name: [] for name in calls}
    deadline = clock() + time_limit_s
    for done in range(rounds):
        if done >= min_rounds and clock() > deadline:
            break
        for name, call in calls.items():
            start = clock()
            call()
            latencies[name].append((clock() - start) * 1e3)
    return [BackendTiming(name, percentile(times, 50), percentile(times, 90), len(times))
            for name, times in latencies.items()]


def decide(net_size: tuple[int, int], key: str, make_call: Callable[[str], Callable[[], object]],
           *, use_cache: bool = True, cache_path: Path | None = None,
           clock: Clock = time.perf_counter) -> BackendDecision:
    """The backend for ``net_size``: pinned, torch without engines, else cached or timed.

    ``make_call(backend)`` returns one extraction of the frame with that backend.
    """
    started = clock()
    fixed = pinned()
    if fixed is not None:
        return BackendDecision(fixed, net_size, f"{fixed}, pinned by ${PIN_ENV}", key=key)
    names = candidates()
    if len(names) == 1:
        reason = (f"torch: no CPU engine (onnxruntime, openvino) is installed; {INSTALL_HINT} "
                  "for the faster ones")
        log.warning("backend auto: %s", reason)
        return BackendDecision("torch", net_size, reason, key=key)
    path = cache_path or cache_file()
    cache = read_json_cache(path, CACHE_VERSION) if use_cache else {}
    entries = cache.get("entries", {})
    entry = entries.get(key)
    if isinstance(entry, dict) and all(isinstance(entry.get(name), dict) for name in names):
        try:
            table = [BackendTiming(name, float(entry[name]["p50_ms"]),
                                   float(entry[name]["p90_ms"]), int(entry[name]["runs"]),
                                   cached=True) for name in names]
        except (KeyError, TypeError, ValueError):
            table = []  # a damaged entry: time again
        if table:
            backend, reason = choose(table)
            return BackendDecision(backend, net_size, reason, table, key, clock() - started)
    table = time_interleaved({name: make_call(name) for name in names})
    backend, reason = choose(table)
    if use_cache:
        entries = {**entries, key: {row.backend: {"p50_ms": row.p50_ms, "p90_ms": row.p90_ms,
                                                  "runs": row.runs} for row in table}}
        write_json_cache(path, {"version": CACHE_VERSION, "entries": entries})
    return BackendDecision(backend, net_size, reason, table, key, clock() - started)


__all__ = ["PIN_ENV", "BackendDecision", "BackendTiming", "cache_file", "cache_key",
           "candidates", "choose", "decide", "pinned", "time_interleaved"]
