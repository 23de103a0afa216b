"""`clidd-bench sizes`: parsing, the ORB-like cap analysis and a tiny end-to-end run.

Structure and arithmetic only; nothing here asserts a speed."""
from __future__ import annotations

import argparse
import csv

import pytest

from clidd_ros.benchmarks import sizes as bench_sizes
from clidd_ros.benchmarks.measure import parse_sizes
from clidd_ros.tools.bench_cli import main


def test_sizes_and_caps_parsing():
    assert parse_sizes("640x480, 1280X720") == [(480, 640), (720, 1280)]
    for bad in ("", "640", "640x", "16x480", "axb"):
        with pytest.raises(ValueError):
            parse_sizes(bad)
    # no cap first, then only caps that shrink the image, largest first
    assert bench_sizes.caps_below([320, 960, 640, 1280], (480, 640)) == [None, 320]
    assert bench_sizes.caps_below([640, 960], (720, 1280)) == [None, 960, 640]


def _row(camera, method, fps, cap=None, backend="torch", pixels=None):
    return {"camera": camera, "method": method, "device": "cpu", "backend": backend,
            "cap_label": cap or "none", "network": f"net{cap}", "fps": fps,
            "pixels": pixels or (10**6 // (cap or 1))}


def test_orb_like_caps_take_the_largest_fast_enough_cap_or_say_how_far_off():
    rows = [_row("1280x720", "ORB", 100.0),
            _row("1280x720", "CLIDD-A48", 30.0, pixels=900_000),
            _row("1280x720", "CLIDD-A48", 90.0, cap=960, pixels=500_000),
            _row("1280x720", "CLIDD-A48", 120.0, cap=640, pixels=200_000),
            _row("1280x720", "CLIDD-A48", 150.0, cap=480, pixels=100_000),
            _row("1280x720", "CLIDD-A48", 20.0, backend="openvino", pixels=900_000),
            _row("1280x720", "CLIDD-A48", 50.0, cap=480, backend="openvino", pixels=100_000)]
    torch_line, engine_line = bench_sizes.orb_like_caps(rows)
    assert torch_line == ("1280x720, CLIDD-A48 cpu/torch vs ORB 100.0 FPS: max_image_size 640 "
                          "(network net640, 120.0 FPS)")
    assert engine_line.endswith("slower at every cap tried; at 480 (network net480) 50.0 FPS "
                                "= 0.50x")
    assert bench_sizes.orb_like_caps([r for r in rows if r["method"] != "ORB"]) == []


def test_tiny_end_to_end_run(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    parser.add_argument("--out")
    bench_sizes.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--sizes", "160x128,96x64",
                              "--caps", "96,64", "--devices", "cpu/torch", "--keypoints",
                              "64", "--repeat", "2", "--row-seconds", "0"])
    assert bench_sizes.run(args) == 0
    with open(tmp_path / "sizes.csv") as stream:
        rows = list(csv.DictReader(stream))
    # per size: ORB, then A48 uncapped and under each cap below the longer side
    assert [(r["camera"], r["method"], r["cap"], r["network"]) for r in rows] == [
        ("160x128", "ORB", "", "160x128"), ("160x128", "CLIDD-A48", "", "160x128"),
        ("160x128", "CLIDD-A48", "96", "96x64"), ("160x128", "CLIDD-A48", "64", "64x32"),
        ("96x64", "ORB", "", "96x64"), ("96x64", "CLIDD-A48", "", "96x64"),
        ("96x64", "CLIDD-A48", "64", "64x32")]
    assert all(int(r["runs"]) == 2 and float(r["keypoints_mean"]) <= 64 for r in rows)
    report = (tmp_path / "sizes.md").read_text()
    assert "| 160x128 | CLIDD-A48 | torch | 96 | 96x64 |" in report
    assert report.count("vs ORB") == 2  # one analysis line per size and CLIDD row
    assert (tmp_path / "fps_vs_size.png").stat().st_size > 1000
    assert "wrote" in capsys.readouterr().out


def test_bad_arguments_are_clear_errors(tmp_path, capsys):
    for bad, words in ((["--sizes", "640"], "WxH"), (["--variants", "Z9"], "unknown variant"),
                       (["--baselines", "FAST"], "ORB and/or SIFT")):
        assert main(["sizes", "--out", str(tmp_path), *bad]) == 2
        assert words in capsys.readouterr().err.splitlines()[-1]
