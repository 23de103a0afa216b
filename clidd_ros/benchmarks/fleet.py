"""`clidd-bench fleet`: `clidd-bag process DIR --out ...` on ``--bags`` bags, one local process
against Ray workers, in one run.

One textured_room bag of ``--frames`` frames is rendered and copied ``--bags`` times (the
copies are processed independently, so rendering one is enough); only its mono topic is
processed. Each configuration runs ``clidd-bag process`` as its own process, the way a user
runs it, and is timed from its summary.json: the wall time of the whole run (Ray's start and
every worker's model load included) and the processing time after the start-up. The Ray
overhead per bag is (ray with 1 worker - local) / bags at the same thread count. Writes
fleet.md into --out (default docs/bench).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..bagtools.fixtures import MONO_TOPIC
from ..report import command_line, machine_lines, markdown_table
from .measure import load_average

DEFAULT_OUT = Path("docs/bench")
BAR = 1.6  # 2 workers >= 1.6x one local process in frames/s


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", type=int, default=8)
    parser.add_argument("--frames", type=int, default=100, help="frames per bag")
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--variant", default="A48")


def configurations(cpus: int) -> list[tuple[str, list[str]]]:
    """(label, engine options): one local process on every core and on one, Ray with one
    worker on every core, Ray with one single-thread worker per core, and that many workers
    oversubscribed."""
    return [
        (f"local, {cpus} threads", ["--engine", "local", "--threads", str(cpus)]),
        ("local, 1 thread", ["--engine", "local", "--threads", "1"]),
        (f"ray, 1 worker x {cpus} threads",
         ["--engine", "ray", "--workers", "1", "--threads", str(cpus)]),
        (f"ray, {cpus} workers x 1 thread",
         ["--engine", "ray", "--workers", str(cpus), "--threads", "1"]),
        (f"ray, {cpus} workers x {cpus} threads (oversubscribed)",
         ["--engine", "ray", "--workers", str(cpus), "--threads", str(cpus)]),
    ]


def _process(inputs: Path, out: Path, options: list[str], variant: str) -> dict:
    command = [sys.executable, "-m", "clidd_ros.tools.bag_cli", "process", str(inputs),
               "--out", str(out), "--topic", MONO_TOPIC, "--variant", variant, "--device",
               "cpu", "--no-progress", *options]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} exited {done.returncode}:\n{done.stderr}")
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "startup_s": summary["startup_seconds"],
            "processing_s": summary["seconds"] - summary["startup_seconds"],
            "frames": summary["frames"]}


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else DEFAULT_OUT
    cpus = len(os.sched_getaffinity(0))
    header = machine_lines()
    rows = []
    with tempfile.TemporaryDirectory(prefix="clidd-bench-fleet-") as tmp:
        inputs = Path(tmp) / "bags"
        first = inputs / "bag_0"
        subprocess.run([sys.executable, "-m", "clidd_ros.tools.bag_cli", "generate",
                        "textured_room", str(first), "--frames", str(args.frames), "--width",
                        str(args.width), "--height", str(args.height)], check=True,
                       capture_output=True)
        for k in range(1, args.bags):
            shutil.copytree(first, inputs / f"bag_{k}")
        for index, (label, options) in enumerate(configurations(cpus)):
            row = {"configuration": label, **_process(inputs, Path(tmp) / f"out_{index}",
                                                      options, args.variant)}
            row["fps_wall"] = row["frames"] / row["wall_s"]
            row["fps_processing"] = row["frames"] / row["processing_s"]
            rows.append(row)
            print(f"{label}: {row['frames']} frames, {row['wall_s']:.1f} s wall "
                  f"({row['fps_wall']:.1f} frames/s), start-up {row['startup_s']:.1f} s",
                  flush=True)
    local, one_worker, per_core = rows[0], rows[2], rows[3]
    best_local = max(rows[:2], key=lambda row: row["fps_wall"])
    for row in rows:
        row["speedup_wall"] = row["fps_wall"] / best_local["fps_wall"]
    overhead = (one_worker["wall_s"] - local["wall_s"]) / args.bags
    overhead_processing = (one_worker["processing_s"] - local["processing_s"]) / args.bags
    ratio = per_core["speedup_wall"]
    verdict = "met" if ratio >= BAR else "not met"
    table = markdown_table(rows, [
        ("configuration", "configuration", ""), ("frames", "frames", "d"),
        ("wall s", "wall_s", ".1f"), ("start-up s", "startup_s", ".1f"),
        ("processing s", "processing_s", ".1f"), ("frames/s (wall)", "fps_wall", ".1f"),
        ("frames/s (after start-up)", "fps_processing", ".1f"),
        ("x the faster local (wall)", "speedup_wall", ".2f")])
    text = "\n".join([
        "# clidd-bench fleet", "",
        f"`{command_line()}`: {args.bags} bags x {args.frames} frames (textured_room, "
        f"{args.width}x{args.height}, mono topic), {args.variant} shipped weights, CPU; each "
        "configuration is one `clidd-bag process DIR --out ...` process (see "
        "clidd_ros/benchmarks/fleet.py).", "",
        *[f"* {line}" for line in header],
        f"* load average (1/5/15 min) at the end: {load_average()}", "",
        table, "",
        f"Ray overhead per bag (1 worker vs local, same threads): {overhead:+.2f} s of wall "
        f"time ({overhead_processing:+.2f} s after start-up; Ray's start and the worker's "
        f"model load: {one_worker['startup_s']:.1f} s vs {local['startup_s']:.1f} s).", "",
        f"Bar: {cpus} workers >= {BAR}x one local process in frames/s (the "
        f"faster of the two local rows, wall time, Ray's start included): {ratio:.2f}x, "
        f"**{verdict}**; after start-up "
        f"{per_core['fps_processing'] / best_local['fps_processing']:.2f}x.", ""])
    out.mkdir(parents=True, exist_ok=True)
    (out / "fleet.md").write_text(text)
    print(text)
    return 0
