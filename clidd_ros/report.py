"""Result tables and files shared by the benchmarks and the fleet summary: what machine measured
them, CSV and markdown tables."""
from __future__ import annotations

import csv
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared"  # beside the checkout
SHARED_VAL_IMAGES = SHARED / "data/images/val"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_lines() -> list[str]:
    """What the figures were measured on, including the load at the time."""
    import cv2
    import torch

    from .runtime import allocator_setting, gil_setting, openmp_setting

    lines = [f"CPU: {cpu_model()}, {os.cpu_count()} logical cores, torch threads "
             f"{torch.get_num_threads()}"]
    if hasattr(os, "getloadavg"):
        load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
        lines.append(f"load average (1/5/15 min) at start: {load}")
    if torch.cuda.is_available():
        lines.append(f"GPU: {torch.cuda.get_device_name(0)}")
    lines.append(f"Python {platform.python_version()}, torch {torch.__version__}, "
                 f"OpenCV {cv2.__version__}, {platform.system()} {platform.release()}")
    lines.append(f"allocator: {allocator_setting()}; {openmp_setting()}; {gil_setting()}")
    return lines


def command_line() -> str:
    return " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])


def fmt(value, spec: str = "") -> str:
    """A table cell: blank for None / NaN, else ``format(value, spec)``."""
    if value is None or value == "" or (isinstance(value, float) and value != value):
        return ""
    return format(value, spec) if spec else str(value)


def write_csv(path: Path, rows: Sequence[dict], fields: Sequence[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, list(fields), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def markdown_table(rows: Sequence[dict], columns: Sequence[tuple[str, str, str]]) -> str:
    """``columns``: (header, row key, format spec); numeric columns (spec given) align right."""
    head = "| " + " | ".join(h for h, _, _ in columns) + " |"
    rule = "|" + "|".join("---:" if spec else "---" for _, _, spec in columns) + "|"
    body = ["| " + " | ".join(fmt(row.get(key), spec) for _, key, spec in columns) + " |"
            for row in rows]
    return "\n".join([head, rule, *body])

