"""What a fleet run reports: a row per input (:class:`InputRow`) and the table and
``summary.json`` over them (:class:`FleetSummary`)."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..bagtools.process import TopicStats
from ..pipeline import AUTO_VARIANT
from ..report import markdown_table

SUMMARY_FILE = "summary.json"



@dataclass
class InputRow:
    """One input of the run, as the table and summary.json show it."""

    name: str
    input: str
    output: str
    state: str = "not processed"  # ok | frames skipped | failed | up to date | interrupted
    frames: int = 0  # features messages written, all image topics
    skipped_frames: int = 0
    keypoints_p50: float | None = None
    matches_p50: float | None = None
    seconds: float = 0.0
    worker: str = ""
    error: str | None = None
    redone: str | None = None  # --resume: why the output that was there is made again
    stale_partials_removed: int = 0
    topics: dict[str, dict] = field(default_factory=dict)

    def finish(self, topics: dict[str, TopicStats], seconds: float, workers: list[str],
               stale_partials: int) -> None:
        self.frames = sum(s.frames for s in topics.values())
        self.skipped_frames = sum(s.skipped for s in topics.values())
        self.state = "frames skipped" if self.skipped_frames else "ok"
        keypoints = [n for s in topics.values() for n in s.keypoint_counts]
        matches = [n for s in topics.values() for n in s.match_counts]
        self.keypoints_p50 = float(np.median(keypoints)) if keypoints else None
        self.matches_p50 = float(np.median(matches)) if matches else None
        self.seconds = seconds
        self.worker = ",".join(dict.fromkeys(workers))
        self.stale_partials_removed = stale_partials
        self.topics = {t: {"frames": s.frames, "skipped": s.skipped,
                           "matches_messages": s.match_messages, "odometry": s.odometry,
                           "odometry_failures": s.odometry_failures}
                       for t, s in topics.items()}

    def fail(self, error: str, worker: str = "") -> None:
        self.state, self.error, self.worker = "failed", error, worker


@dataclass
class FleetSummary:
    out_dir: Path
    engine: str
    workers: int
    threads: int | None
    rows: list[InputRow]
    seconds: float = 0.0
    interrupted: bool = False
    startup_seconds: float = 0.0  # the variant choice, Ray and every worker's model load
    variant_choice: str | None = None  # variant auto: what was chosen for the run, and why

    @property
    def problems(self) -> list[InputRow]:
        return [r for r in self.rows if r.state in ("failed", "frames skipped")]

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.rows)

    def table(self) -> str:
        return markdown_table([dataclasses.asdict(r) for r in self.rows], [
            ("input", "name", ""), ("state", "state", ""), ("frames", "frames", "d"),
            ("keypoints p50", "keypoints_p50", ".0f"), ("matches p50", "matches_p50", ".0f"),
            ("seconds", "seconds", ".1f"), ("worker", "worker", "")])

    def lines(self) -> list[str]:
        rate = self.frames / self.seconds if self.seconds > 0 else 0.0
        threads = self.threads or "default"
        lines = [self.table(), "",
                 f"{len(self.rows)} inputs, {self.frames} frames in {self.seconds:.1f} s "
                 f"({rate:.1f} frames/s; engine {self.engine}, workers {self.workers} x "
                 f"torch threads {threads}, start-up {self.startup_seconds:.1f} s); "
                 f"summary in {self.out_dir / SUMMARY_FILE}"]
        if self.variant_choice:
            lines.append(f"variant {AUTO_VARIANT}: {self.variant_choice}")
        for row in self.rows:
            if row.redone:
                lines.append(f"redone: {row.input}: {row.redone}")
        for row in self.problems:
            reason = row.error or f"{row.skipped_frames} frames skipped (warnings above)"
            lines.append(f"{row.state}: {row.input}: {reason}")
        return lines

    def write_json(self) -> Path:
        path = self.out_dir / SUMMARY_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({
            "engine": self.engine, "workers": self.workers, "threads": self.threads,
            "seconds": self.seconds, "startup_seconds": self.startup_seconds,
            "frames": self.frames, "interrupted": self.interrupted,
            "variant_choice": self.variant_choice,
            "failed": [r.input for r in self.rows if r.state == "failed"],
            "frames_skipped": [r.input for r in self.rows if r.state == "frames skipped"],
            "inputs": [dataclasses.asdict(r) for r in self.rows]}, indent=2) + "\n")
        return path
