"""`clidd-bench sizes`: extraction cost against camera resolution, CLIDD beside ORB.

CLIDD's cost grows with the pixels the network sees, ORB's much less, so at 720p / 1080p the
question a user asks is which ``max_image_size`` (the extractor's cap: the network input is
resized down to that longer side, keypoints come back in camera pixels) gives ORB-like speed.
For every camera size (``--sizes``, W x H) this times ORB on the full image, as an ORB user
runs it, and each CLIDD variant on each backend without a cap and under every ``--caps``
value smaller than the image; ``--keypoints`` budget for all. The images of a size are the
fair ones of `clidd-bench extract` at that size (validation photos on which ORB finds >= 95 %
of the budget; the same for every row of that size). Timing per row as `clidd-bench extract`
(one warm-up, then up to ``--repeat`` calls within ``--row-seconds``).

Outputs in ``--out`` (default bench_output/sizes): sizes.csv, sizes.md (the table and, per
camera size, the largest cap at which each CLIDD row is at least as fast as ORB) and
fps_vs_size.png (FPS against the pixels the method processes, log axes).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..extractor import network_size
from ..report import markdown_table, write_csv
from .extract import benchmark_images, clidd_subject, measure_row, opencv_subject, parse_targets
from .measure import (
    OPENCV_BASELINES,
    bullets,
    line_plot,
    names,
    parse_int_list,
    parse_sizes,
    row_printer,
    start_run,
    variant_list,
    write_report,
)

DEFAULT_OUT = Path("bench_output/sizes")
DEFAULT_SIZES = "320x240,640x480,1280x720,1920x1080"
DEFAULT_CAPS = "960,640,480,320"
FIELDS = ("camera", "method", "device", "backend", "cap", "network", "pixels",
          "keypoints", "keypoints_mean", "fps", "p50_ms", "p99_ms", "runs")
COLUMNS = (("camera", "camera", ""), ("method", "method", ""), ("backend", "backend", ""),
           ("max_image_size", "cap_label", ""), ("network input", "network", ""),
           ("kp found", "keypoints_mean", ".0f"), ("FPS", "fps", ".1f"),
           ("p50 ms", "p50_ms", ".1f"), ("p99 ms", "p99_ms", ".1f"), ("n", "runs", "d"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default=DEFAULT_SIZES,
                        help="camera sizes WxH, comma-separated (default: %(default)s)")
    parser.add_argument("--caps", default=DEFAULT_CAPS,
                        help="max_image_size values to try below each camera's longer side "
                             "(default: %(default)s)")
    parser.add_argument("--variants", default="A48", help="CLIDD variants (default: A48)")
    parser.add_argument("--devices", default="auto",
                        help="device/backend list (default: every CPU engine installed, "
                             "and the GPU when present)")
    parser.add_argument("--keypoints", type=int, default=1024)
    parser.add_argument("--repeat", type=int, default=10, help="most timed calls per row")
    parser.add_argument("--row-seconds", type=float, default=4.0,
                        help="stop timing a row after this long (at least 3 calls)")
    parser.add_argument("--baselines", default="ORB", help="OpenCV baselines: ORB and/or SIFT")
    parser.add_argument("--random-weights", action="store_true",
                        help="random CLIDD weights (speed does not depend on their values)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")


def caps_below(caps: list[int], size: tuple[int, int]) -> list[int | None]:
    """None (no cap) then every cap smaller than the image's longer side, largest first."""
    return [None, *sorted({c for c in caps if c < max(size)}, reverse=True)]


def _with_size(row: dict, camera: tuple[int, int], cap: int | None,
               network: tuple[int, int]) -> dict:
    return {**row, "camera": f"{camera[1]}x{camera[0]}", "cap": cap or "",
            "cap_label": cap or "none", "network": f"{network[1]}x{network[0]}",
            "pixels": network[0] * network[1]}


def collect_rows(args, progress) -> tuple[list[dict], list[str]]:
    variants = variant_list(args.variants)
    baselines = [b.upper() for b in names(args.baselines)]
    if any(b not in OPENCV_BASELINES for b in baselines):
        raise ValueError(f"baselines are ORB and/or SIFT, got {args.baselines!r}")
    targets = parse_targets(args.devices)
    caps = parse_int_list(args.caps) if args.caps else []
    rows, notes = [], []
    for camera in parse_sizes(args.sizes):
        chosen = benchmark_images(None, args.keypoints, camera)
        notes.append(f"{camera[1]}x{camera[0]}: {chosen.source}")
        for name in baselines:
            row = measure_row(opencv_subject(name, args.keypoints, chosen.images), args.keypoints,
                          args.repeat, args.row_seconds)
            rows.append(_with_size(row, camera, None, camera))
            progress(rows[-1])
        for variant in variants:
            for device, backend in targets:
                for cap in caps_below(caps, camera):
                    subject = clidd_subject(variant, device, backend, args.keypoints,
                                            chosen.images, args.random_weights, cap)
                    row = measure_row(subject, args.keypoints, args.repeat, args.row_seconds)
                    rows.append(_with_size(row, camera, cap, network_size(*camera, cap)))
                    progress(rows[-1])
    return rows, notes


def orb_like_caps(rows: list[dict], baseline: str = "ORB") -> list[str]:
    """Per camera size and CLIDD row (variant, device/backend): the largest cap at which it is
    at least as fast as ``baseline`` on the full image, or how far the smallest cap misses."""
    lines = []
    for camera in dict.fromkeys(r["camera"] for r in rows):
        here = [r for r in rows if r["camera"] == camera]
        reference = next((r for r in here if r["method"] == baseline), None)
        if reference is None:
            continue
        groups = dict.fromkeys((r["method"], r["device"], r["backend"]) for r in here
                               if r["method"].startswith("CLIDD-"))
        for method, device, backend in groups:
            own = [r for r in here if (r["method"], r["device"], r["backend"]) ==
                   (method, device, backend)]
            fast = [r for r in own if float(r["fps"]) >= float(reference["fps"])]
            name = f"{camera}, {method} {device}/{backend} vs {baseline} " \
                   f"{float(reference['fps']):.1f} FPS"
            if fast:
                best = max(fast, key=lambda r: r["pixels"])
                lines.append(f"{name}: max_image_size {best['cap_label']} (network "
                             f"{best['network']}, {float(best['fps']):.1f} FPS)")
            else:
                smallest = min(own, key=lambda r: r["pixels"])
                lines.append(f"{name}: slower at every cap tried; at {smallest['cap_label']} "
                             f"(network {smallest['network']}) {float(smallest['fps']):.1f} FPS "
                             f"= {float(smallest['fps']) / float(reference['fps']):.2f}x")
    return lines


def plot_fps_vs_size(rows: list[dict], path: Path) -> None:
    lines: dict[str, list[tuple[float, float]]] = {}
    for row in rows:
        label = row["method"] if not row["method"].startswith("CLIDD-") else \
            f"{row['method']} ({row['device']}/{row['backend']})"
        lines.setdefault(label, []).append((int(row["pixels"]), float(row["fps"])))
    line_plot(lines, path, xlabel="pixels processed (network input for CLIDD, full image "
              "for OpenCV)", ylabel="FPS (full extraction)", title="Speed against image size")


PROGRESS = ("{camera:>9} {method:<10} {backend:<11} cap {cap_label!s:>5} net {network:>9} "
            "found {keypoints_mean:6.0f} {fps:8.1f} FPS")


def execute(args: argparse.Namespace) -> dict:
    out, header = start_run(args, DEFAULT_OUT)
    rows, notes = collect_rows(args, row_printer(PROGRESS))
    write_csv(out / "sizes.csv", rows, FIELDS)
    plot_fps_vs_size(rows, out / "fps_vs_size.png")
    caps = orb_like_caps(rows)
    table = markdown_table(rows, COLUMNS)
    write_report(out / "sizes.md", "clidd-bench sizes", header, [
        table, "", "Largest max_image_size at ORB's speed or better (this run):", "",
        *bullets(caps), "", "Images:", "", *bullets(notes)])
    print("\n" + table + "\n\n" + "\n".join(caps))
    print(f"\nwrote {out}/ (sizes.csv, sizes.md, fps_vs_size.png)")
    return {"rows": rows, "caps": caps, "notes": notes}


def run(args: argparse.Namespace) -> int:
    execute(args)
    return 0
