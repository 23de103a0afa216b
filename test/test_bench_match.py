"""`clidd-bench match`: a tiny run of both phases (the node phase over real DDS, the matcher
node as its own process). Nothing here asserts a speed: only that every subject was timed,
its matches counted, the bars computed from the figures and the node's latency reported."""
from __future__ import annotations

import csv
import re

import pytest

from clidd_ros.benchmarks import match as bench_match
from clidd_ros.tools.bench_cli import build_parser


def test_bars_are_ratios_of_the_medians():
    rows = [{"subject": "extract A48 640x480", "method": "", "n": 1024, "dim": "",
             "p50_ms": 20.0},
            {"subject": "match", "method": "dual_softmax", "n": 1024, "dim": 48, "p50_ms": 8.0},
            {"subject": "match", "method": "mnn", "n": 1024, "dim": 48, "p50_ms": 6.0}]
    lines = bench_match.bar_lines(rows)
    assert len(lines) == 2  # no M64 reference: its bar is not claimed
    assert "0.40x A48 640x480" in lines[0] and lines[0].endswith("met")
    assert "0.30x A48 640x480" in lines[1] and lines[1].endswith("NOT met")


@pytest.mark.usefixtures("ros_domain_id")
def test_bench_match_reports_both_phases(tmp_path):
    args = build_parser().parse_args(["match", "--n", "64", "300", "--dim", "8", "--rounds",
                                      "2", "--no-references", "--node-frames", "6",
                                      "--node-rate", "5", "--out", str(tmp_path)])
    assert bench_match.run(args) == 0
    with open(tmp_path / "match.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert {(r["method"], r["n"]) for r in rows} == {
        (m, n) for m in ("dual_softmax", "mnn") for n in ("64", "300")}
    for row in rows:  # noisy permutations: (nearly) every keypoint finds its partner
        assert int(row["rounds"]) == 2 and float(row["p50_ms"]) > 0
        assert int(row["matches"]) > 0.9 * int(row["n"]), row
    report = (tmp_path / "match.md").read_text()
    assert "CPU: " in report and "torch threads 1" in report
    node = re.search(r"(\d+) A48 features messages .* p50 ([\d.]+) ms, p99 ([\d.]+) ms "
                     r"\((\d+) matched\); the node's own latency .* p50 ([\d.]+) ms", report)
    assert node, report
    assert int(node.group(1)) == 6 and 1 <= int(node.group(4)) <= 6
    assert re.search(r"CPU time of the node process per message .*: [\d.]+ ms", report), report
    section = bench_match.section(tmp_path)  # what `clidd-bench all` puts in benchmarks.md
    assert section[0].startswith("## Matching speed") and "| method |" in "\n".join(section)
