"""`clidd-bench node` and `clidd-bench soak`, tiny runs over real DDS with the shipped A48.

They start the extractor (and matcher) as their own processes with the same command lines a
user's run gets (shipped weights: no `weights` override), so a node that cannot start fails
here instead of hanging a benchmark. Nothing here asserts a speed: only that every phase ran,
reported its figures, and that every frame is accounted for.
"""
from __future__ import annotations

import re

import pytest

from clidd_ros.benchmarks import node as bench_node
from clidd_ros.tools.bench_cli import build_parser

pytestmark = pytest.mark.usefixtures("ros_domain_id")

SMALL = ["--width", "160", "--height", "128", "--keypoints", "64"]


def test_extractor_command_omits_an_empty_weights_override():
    """rcl cannot parse `-p weights:=` (the node then exits 1 before it subscribes)."""
    args = build_parser().parse_args(["node", *SMALL])
    assert not any(a.startswith("weights:=") for a in bench_node.extractor_command(args, ""))
    assert "weights:=random" in bench_node.extractor_command(args, "random")


def test_bench_node_reports_every_phase(tmp_path):
    args = build_parser().parse_args(["node", *SMALL, "--frames", "5", "--rate", "10",
                                      "--seconds", "1", "--out", str(tmp_path)])
    assert bench_node.run(args) == 0
    report = (tmp_path / "node.md").read_text()
    for phase in ("node overhead (", "of which in the node", "transport floor",
                  "node overhead across processes", "rate (", "allocator: "):
        assert phase in report, report
    frames = re.search(r"overhead \(.*?, (\d+) frames, one at a time\): median (-?[\d.]+) ms",
                       report)
    assert frames and int(frames.group(1)) == 5, report
    # The node's own part is reported (a number, not nan) and lies within the overhead.
    own = re.search(r"of which in the node .*?: (-?[\d.]+) ms; the rest", report)
    assert own and 0 < float(own.group(1)) <= float(frames.group(2)) + 5, report
    rate = re.search(r"(\d+) of (\d+) frames not processed \(diagnostics: dropped (\d+), lost "
                     r"in transport (\d+)", report)
    assert rate and int(rate.group(2)) == 10, report
    # Frames not seen on `features` are the ones the node reports as dropped or lost.
    assert int(rate.group(1)) == int(rate.group(3)) + int(rate.group(4)), report


def test_bench_soak_accounts_for_every_frame(tmp_path):
    from clidd_ros.benchmarks import soak as bench_soak

    args = build_parser().parse_args([
        "soak", *SMALL, "--rate", "10", "--seconds", "2", "--warmup", "1", "--window", "1",
        "--burst-factor", "3", "--burst-seconds", "1", "--segment-seconds", "3",
        "--subscribers", "2", "--slow-delay", "0.2", "--out", str(tmp_path)])
    code = bench_soak.run(args)
    report = (tmp_path / "soak.md").read_text()
    assert code in (0, 1), report  # 1 = a timing bar failed on this machine, not an error
    for line in ("[held] every frame accounted for in /diagnostics",
                 "[held] nodes exit 0 on SIGINT"):
        assert line in report, report
    for phase in ("- soak ", "burst ", "subscribers: extractor processed"):
        assert phase in report, report
    soak = re.search(r"(\d+) frames in .*?, (\d+) features out", report)
    assert soak and int(soak.group(2)) <= int(soak.group(1)), report
    assert (tmp_path / "soak_latency.csv").read_text().count("\n") >= 2
