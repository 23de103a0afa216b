"""`variant: auto`: which CLIDD variant to run within a latency budget on this machine.

ROS-free. ``select_variant`` times candidate variants on the actual device, backend and image
size (random weights: speed does not depend on their values), at most ``time_limit_s``
(default 10 s) in all, and caches the timings per machine/device/backend/size in a user
cache file, so a restart does not time again.

Nothing assumes an order of speeds: every candidate is timed (cheapest by the paper's GFLOPs
first, only so that the time limit cuts the slow ones), and the choice is made from the
speed/accuracy Pareto front of what was timed. Timing a variant stops as soon as
``MISSES_TO_STOP`` of its calls exceeded the budget: its p90 over at most
``RUNS_PER_VARIANT`` calls can then no longer meet it, so a slow variant costs a warm-up and
two calls. A variant is not started when its set-up (building it and the untimed warm-up
call) and two calls, extrapolated from the previous variant's by the paper's GFLOPs ratio,
would end past the time limit. ``progress`` gets a line when the timing starts and one per
variant; ``interrupted`` is asked between calls, and True ends the timing with
:class:`TimingInterrupted` (a node shutting down).

The choice, among the timed variants whose p90 meets the budget: the fastest one that no
slower one beats beyond the noise of the real pairs, i.e. for which no slower variant's
paired-bootstrap AUC@10 gain over it has a 5th percentile above zero (the manifest's
``real_metrics.pose.versus``, written by ``clidd-train record``; a pair without that figure
counts as no gain). A slower variant is paid for only when it is surely better. Without
any paired figures, the most accurate by the order below. When no variant meets the budget,
the fastest timed one, with ``met=False`` and a reason saying so.

Accuracy order: the relative-pose AUC@10 on real image pairs from the shipped manifest
(``clidd_ros/weights/manifest.json``, "variants" -> {V: {"real_metrics": {"pose":
{"AUC@10": ...}}}}, measured by ``clidd-eval pose``) when every candidate has it, otherwise
the paper's order (``PAPER_ORDER``). The synthetic-homography MHA@3 is not used: it
saturates at 100 for most variants and cannot rank them.
"""
from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .model.config import PAPER_GFLOPS, VARIANTS
from .timing import (
    Clock,
    percentile,
    read_json_cache,
    time_calls,
    user_cache_dir,
    write_json_cache,
)

PAPER_ORDER = ("A48", "N64", "T64", "S64", "M64", "L64", "G128", "E128", "U128")
ACCURACY_METRIC = ("real_metrics", "pose", "AUC@10")
ACCURACY_SOURCE = "manifest real pose AUC@10"
CACHE_ENV = "CLIDD_VARIANT_CACHE"
DEFAULT_TIME_LIMIT_S = 10.0
RUNS_PER_VARIANT = 10
MISSES_TO_STOP = 2  # of <= 11 calls: p90 then lies between two calls over the budget
CACHE_VERSION = 1

Runner = Callable[[], object]  # one extraction of the timing image


class TimingInterrupted(RuntimeError):
    """``select_variant`` was asked to stop (its ``interrupted`` said so) before it chose."""


@dataclass
class VariantTiming:
    variant: str
    p50_ms: float
    p90_ms: float
    runs: int
    cached: bool = False


@dataclass
class Decision:
    """What ``select_variant`` chose, and the table it chose from (for logs and diagnostics)."""

    variant: str
    budget_ms: float
    met: bool
    reason: str
    table: list[VariantTiming]
    order: list[str]  # candidates, least to most accurate
    order_source: str  # ACCURACY_SOURCE or "paper"
    key: str  # cache key: machine, device, backend, size, keypoints
    elapsed_s: float
    untimed: list[str] = field(default_factory=list)  # candidates left out, with why

    def table_lines(self) -> list[str]:
        lines = [f"variant auto: budget p90 <= {self.budget_ms:.1f} ms on {self.key}",
                 f"  {'variant':<8}{'p50 ms':>9}{'p90 ms':>9}{'runs':>6}  source"]
        for row in self.table:
            mark = "  <- chosen" if row.variant == self.variant else ""
            lines.append(f"  {row.variant:<8}{row.p50_ms:>9.1f}{row.p90_ms:>9.1f}{row.runs:>6}  "
                         f"{'cache' if row.cached else 'timed'}{mark}")
        lines += [f"  {note}" for note in self.untimed]
        lines.append(f"  {self.reason}")
        return lines

    def as_dict(self) -> dict:
        return asdict(self)


def budget_ms(target_fps: float | None = None, latency_budget_ms: float | None = None) -> float:
    """The latency budget: ``latency_budget_ms`` if given (> 0), else 1000 / ``target_fps``."""
    if latency_budget_ms is not None and latency_budget_ms > 0:
        return float(latency_budget_ms)
    if target_fps is not None and target_fps > 0:
        return 1000.0 / float(target_fps)
    raise ValueError("variant 'auto' needs target_fps > 0 or latency_budget_ms > 0 "
                     f"(got target_fps={target_fps}, latency_budget_ms={latency_budget_ms})")


def accuracy_order(candidates: Sequence[str], manifest: dict | None = None
                   ) -> tuple[list[str], str]:
    """Candidates from least to most accurate, and where the order came from."""
    unknown = [v for v in candidates if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown}; choose among {', '.join(VARIANTS)}")
    if manifest is None:
        from .model.weights import load_manifest
        manifest = load_manifest()
    entries = manifest.get("variants", {})
    scores = {v: _metric(entries.get(v, {}), ACCURACY_METRIC) for v in candidates}
    if candidates and all(isinstance(s, (int, float)) for s in scores.values()):
        return sorted(candidates, key=lambda v: (scores[v], PAPER_ORDER.index(v))), \
            ACCURACY_SOURCE
    return sorted(candidates, key=PAPER_ORDER.index), "paper"


def _metric(entry: dict, path: Sequence[str]):
    for key in path:
        entry = entry.get(key) if isinstance(entry, dict) else None
    return entry


def default_candidates(manifest: dict | None = None) -> list[str]:
    """The variants with shipped weights, or all nine when nothing is shipped yet."""
    if manifest is None:
        from .model.weights import load_manifest
        manifest = load_manifest()
    shipped = [v for v in manifest.get("variants", {}) if v in VARIANTS]
    return shipped or list(VARIANTS)


def paired_gains(manifest: dict) -> dict[str, dict[str, float]]:
    """{V: {W: 5th percentile of V's paired AUC@10 gain over W}} from the manifest, kept only
    where the figure was measured on the file W ships now."""
    entries = manifest.get("variants", {})
    gains = {}
    for variant, entry in entries.items():
        versus = _metric(entry, ("real_metrics", "pose", "versus")) or {}
        gains[variant] = {other: float(record["interval"][0])
                          for other, record in versus.items()
                          if entries.get(other, {}).get("sha256") == record.get("sha256")}
    return {v: g for v, g in gains.items() if g}


def choose(table: Sequence[VariantTiming], order: Sequence[str], budget: float,
           gains: dict[str, dict[str, float]] | None = None) -> tuple[str, bool, str]:
    """(variant, met, reason): among the rows with p90 <= budget, the fastest that no slower
    one beats beyond the noise (``gains``, see :func:`paired_gains`); without ``gains`` the
    most accurate by ``order``. No row within the budget: the fastest."""
    if not table:
        raise ValueError("no variant could be timed")
    rank = {v: i for i, v in enumerate(order)}
    within = sorted((row for row in table if row.p90_ms <= budget), key=lambda r: r.p90_ms)
    if within and gains:
        for index, row in enumerate(within):  # the last one has nothing slower: always taken
            if not any(gains.get(slower.variant, {}).get(row.variant, 0.0) > 0
                       for slower in within[index + 1:]):
                return row.variant, True, (
                    f"chose {row.variant}: p90 {row.p90_ms:.1f} ms <= {budget:.1f} ms, the "
                    "fastest variant that no slower one within the budget beats beyond the "
                    "noise of the real pairs (paired AUC@10 gain, 5th percentile > 0)")
    if within:
        best = max(within, key=lambda row: rank[row.variant])
        return best.variant, True, (f"chose {best.variant}: the most accurate variant with "
                                    f"p90 {best.p90_ms:.1f} ms <= {budget:.1f} ms")
    fastest = min(table, key=lambda row: row.p90_ms)
    return fastest.variant, False, (f"budget NOT met: no variant has p90 <= {budget:.1f} ms; "
                                    f"took the fastest, {fastest.variant} "
                                    f"(p90 {fastest.p90_ms:.1f} ms)")


def _usable(entry: dict | None, budget: float) -> bool:
    """A cached timing decides only with all its runs, or when it already misses the budget
    (a row cut short by misses or the time limit is timed again for a larger budget)."""
    return entry is not None and (entry["runs"] >= RUNS_PER_VARIANT or entry["p90_ms"] > budget)


def _misses_budget(budget: float) -> Callable[[list[float]], bool]:
    """Stop rule for timing: enough calls over the budget that p90 cannot meet it."""
    return lambda latencies: sum(t > budget for t in latencies) >= MISSES_TO_STOP


def cache_file() -> Path:
    """``$CLIDD_VARIANT_CACHE``, else ``$XDG_CACHE_HOME/clidd_ros/variant_timings.json``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return user_cache_dir() / "variant_timings.json"


def _entries(cache: dict, key: str) -> dict[str, dict]:
    """The well-formed cached timings under ``key`` (anything else is timed again)."""
    entries = cache.get("entries", {}).get(key, {})
    if not isinstance(entries, dict):
        return {}
    fields = ("p50_ms", "p90_ms", "runs")
    return {v: {f: e[f] for f in fields} for v, e in entries.items()
            if v in VARIANTS and isinstance(e, dict)
            and all(isinstance(e.get(f), (int, float)) for f in fields)}


def _start_estimate_s(previous: VariantTiming, setup_s: float, variant: str) -> float:
    """What starting ``variant`` costs before its timing can stop: its set-up (build and
    warm-up call, ``setup_s`` for the previous variant) and two calls, extrapolated from the
    previous row by the paper's GFLOPs ratio (an over-estimate: fixed costs do not grow with
    the network)."""
    growth = max(1.0, PAPER_GFLOPS[variant] / PAPER_GFLOPS[previous.variant])
    return (setup_s + 2 * previous.p90_ms / 1e3) * growth


def cache_key(device: str, backend: str, net_size: tuple[int, int], max_keypoints: int,
              nms_radius: int) -> str:
    import torch

    host = platform.node() or "host"
    if device.startswith("cuda"):
        hardware = torch.cuda.get_device_name(torch.device(device))
    else:
        hardware = f"{platform.processor() or platform.machine()} x{os.cpu_count()}"
    height, width = net_size
    return (f"{host}/{hardware}/{device}/{backend}/{height}x{width}/kp{max_keypoints}/"
            f"nms{nms_radius}/torch{torch.__version__}")


def timing_image(image_size: tuple[int, int]) -> np.ndarray:
    """A deterministic textured RGB image (blurred noise) with plenty of keypoints."""
    import cv2

    height, width = image_size
    noise = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 1.5)


def extractor_runner(device: str, backend: str, image_size: tuple[int, int],
                     max_keypoints: int, nms_radius: int, max_image_size: int | None = None
                     ) -> Callable[[str], Runner]:
    """Factory of real runners: variant -> a call doing one extraction of the timing image."""
    from .extractor import Extractor

    image = timing_image(image_size)

    def make(variant: str) -> Runner:
        extractor = Extractor(variant, weights="random", device=device, backend=backend,
                              max_keypoints=max_keypoints, nms_radius=nms_radius,
                              max_image_size=max_image_size)
        return lambda: extractor(image)

    return make


def select_variant(
    *,
    target_fps: float | None = None,
    latency_budget_ms: float | None = None,
    device: str = "auto",
    backend: str = "auto",
    image_size: tuple[int, int] = (480, 640),
    max_keypoints: int = 1024,
    nms_radius: int = 2,
    max_image_size: int | None = None,
    candidates: Sequence[str] | None = None,
    time_limit_s: float = DEFAULT_TIME_LIMIT_S,
    use_cache: bool = True,
    cache_path: str | Path | None = None,
    manifest: dict | None = None,
    make_runner: Callable[[str], Runner] | None = None,
    clock: Clock = time.monotonic,
    key: str | None = None,
    progress: Callable[[str], None] | None = None,
    interrupted: Callable[[], bool] | None = None,
) -> Decision:
    """Time the candidates (or read their cached timings) and choose; see the module doc.

    ``image_size`` is the (height, width) of the images the extractor will get and
    ``max_image_size`` its cap (the cache key holds the network size). ``make_runner`` and
    ``clock`` are injectable (tests); by default real extractors are timed. ``key``
    overrides the cache key (tests); by default it names host, CPU/GPU, device, backend,
    size, keypoints, NMS radius and torch version. ``progress`` and ``interrupted``: see the
    module docstring (TimingInterrupted keeps what was timed in the cache).
    """
    started = clock()
    budget = budget_ms(target_fps, latency_budget_ms)
    if manifest is None:
        from .model.weights import load_manifest
        manifest = load_manifest()
    order, order_source = accuracy_order(
        list(candidates) if candidates else default_candidates(manifest), manifest)
    if make_runner is None or key is None:
        from .backends import resolve_backend
        from .extractor import resolve_device

        resolved = resolve_device(device)
        backend = resolve_backend(backend, resolved)
        device = str(resolved)
    if key is None:
        from .extractor import network_size

        key = cache_key(device, backend, network_size(*image_size, max_image_size or None),
                        max_keypoints, nms_radius)
    make_runner = make_runner or extractor_runner(device, backend, image_size, max_keypoints,
                                                  nms_radius, max_image_size or None)
    path = Path(cache_path) if cache_path else cache_file()
    cache = read_json_cache(path, CACHE_VERSION) if use_cache else {}
    cached = _entries(cache, key)

    deadline = started + time_limit_s
    table: list[VariantTiming] = []
    untimed: list[str] = []
    measured_any = False
    setup_s = 0.0  # the last timed variant's build and warm-up call
    stopped = interrupted or (lambda: False)
    misses = _misses_budget(budget)
    report = progress or (lambda line: None)
    report(f"variant auto: timing {len(order)} variants at {image_size[1]}x{image_size[0]} "
           f"for p90 <= {budget:.1f} ms (at most {time_limit_s:g} s; cached for the next start)")
    for number, variant in enumerate(
            sorted(order, key=lambda v: (PAPER_GFLOPS[v], PAPER_ORDER.index(v))), 1):
        if stopped():
            break
        if _usable(cached.get(variant), budget):
            row = VariantTiming(variant, **cached[variant], cached=True)
        elif table and clock() + _start_estimate_s(table[-1], setup_s, variant) > deadline:
            untimed.append(f"{variant}: not timed (time limit {time_limit_s:g} s)")
            continue
        else:
            begun = clock()
            latencies = time_calls(make_runner(variant), RUNS_PER_VARIANT, deadline=deadline,
                                   clock=clock, stop=lambda lat: misses(lat) or stopped())
            setup_s = max(0.0, clock() - begun - sum(latencies) / 1e3)
            row = VariantTiming(variant, percentile(latencies, 50), percentile(latencies, 90),
                                len(latencies))
            cached[variant] = {"p50_ms": row.p50_ms, "p90_ms": row.p90_ms, "runs": row.runs}
            measured_any = True
            if stopped():  # cut short: cached (timed again unless it already misses), no row
                break
        table.append(row)
        report(f"variant auto: {variant} p90 {row.p90_ms:.1f} ms "
               f"({'cache' if row.cached else 'timed'}; {number} of {len(order)})")
    if use_cache and measured_any:
        cache = {"version": CACHE_VERSION, "entries": {**cache.get("entries", {}), key: cached}}
        write_json_cache(path, cache)
    if stopped():
        raise TimingInterrupted(f"variant auto: timing interrupted after {len(table)} of "
                                f"{len(order)} variants")
    variant, met, reason = choose(table, order, budget, paired_gains(manifest))
    return Decision(variant, budget, met, reason, table, order, order_source, key,
                    clock() - started, untimed)


__all__ = ["Decision", "TimingInterrupted", "VariantTiming", "PAPER_ORDER", "accuracy_order",
           "budget_ms", "cache_file", "choose", "default_candidates", "paired_gains",
           "select_variant"]
