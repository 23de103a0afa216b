"""`clidd-bench extract`: operation counting, bars, tables and a tiny end-to-end run.

Structure and arithmetic only; nothing here asserts a speed.
"""
from __future__ import annotations

import csv

import pytest
import torch
import torch.nn.functional as F

from clidd_ros.benchmarks import extract as bench_extract
from clidd_ros.benchmarks.measure import parse_int_list
from clidd_ros.model import build_model, fuse_bn
from clidd_ros.model.config import PAPER_GFLOPS, VARIANTS
from clidd_ros.tools.bench_cli import SUBCOMMANDS, build_parser, main


def test_count_ops_counts_conv_matmul_and_sampling_exactly():
    conv = torch.nn.Conv2d(3, 4, 3, padding=1)
    x = torch.rand(1, 3, 8, 8)
    assert bench_extract.count_ops(lambda: conv(x)) == {"macs": 4 * 3 * 9 * 64,
                                                        "sampling_macs": 0.0}
    a, b = torch.rand(2, 5, 7), torch.rand(2, 7, 3)
    assert bench_extract.count_ops(lambda: a @ b)["macs"] == 2 * 5 * 7 * 3
    grid = torch.rand(1, 10, 4, 2) * 2 - 1
    feature = torch.rand(1, 6, 12, 16)
    counted = bench_extract.count_ops(lambda: F.grid_sample(feature, grid, align_corners=False))
    assert counted == {"macs": 0.0, "sampling_macs": 4 * 6 * 10 * 4}
    up = bench_extract.count_ops(
        lambda: F.interpolate(feature, scale_factor=2, mode="bilinear", align_corners=False))
    assert up["sampling_macs"] == 4 * 6 * 24 * 32


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_counted_macs_match_the_paper_gflops_column(variant):
    """The paper's GFLOPs column is the conv + matmul MAC count at 480x640, 1024 keypoints,
    printed to two decimals: ours are within 0.01 GMACs or 1 % of it (the counted figures
    fall short by 0.003 to 0.012)."""
    counts = bench_extract.count_clidd_ops(fuse_bn(build_model(variant)), 1024)
    assert counts["macs"] / 1e9 == pytest.approx(PAPER_GFLOPS[variant], rel=0.01, abs=0.01)
    parts = counts["backbone_macs"] + counts["detect_macs"] + counts["describe_macs"]
    assert parts == counts["macs"]


def test_description_count_grows_linearly_with_keypoints():
    model = fuse_bn(build_model("A48"))
    small, large = (bench_extract.count_clidd_ops(model, n) for n in (1024, 4096))
    assert large["describe_macs"] == pytest.approx(4 * small["describe_macs"])
    assert large["backbone_macs"] == small["backbone_macs"]


def _row(method, fps, keypoints=1024, device="cpu"):
    return {"method": method, "fps": fps, "keypoints": keypoints, "device": device}


def test_bars_report_met_and_not_met_with_figures():
    rows = [_row("CLIDD-A48", 100.0), {**_row("CLIDD-A48", 80.0), "backend": "torch"},
            _row("ALIKED-N32", 4.0), {**_row("ORB", 150.0), "keypoints_mean": 1010.0},
            {**_row("CLIDD-M64", 30.0), "backend": "torch"},
            {**_row("CLIDD-M64", 42.0), "backend": "openvino"}]
    accuracy = [{"method": "CLIDD-A48", "dataset": "synthetic", "setting": "default",
                 "MHA@3": "70.0", "weights": "shipped"},
                {"method": "ORB", "dataset": "synthetic", "setting": "default", "MHA@3": "50"}]
    aliked, orb, m64 = bench_extract.check_bars(rows, accuracy)
    assert aliked.startswith("A48 >= 20x") and ": met (100.0 vs 4.0 FPS = 25.0x)" in aliked
    assert "NOT met (100.0 vs 150.0 FPS, ORB found 1010 keypoints" in orb
    assert "A48 70.0 vs ORB 50.0: higher" in orb
    # each variant at its fastest backend; the M64 bar compares that backend with torch
    assert m64 == "M64 >= 1.3x its torch FPS: met (42.0 on openvino vs 30.0 on torch = 1.40x)"
    rows[-1]["fps"] = 33.0
    assert "NOT met (33.0 on openvino vs 30.0 on torch = 1.10x)" in \
        bench_extract.check_bars(rows, accuracy)[2]
    missing = bench_extract.check_bars([_row("CLIDD-A48", 1.0, keypoints=4096)], [])
    assert all("not measured" in line for line in missing)


def test_fair_images_give_orb_its_budget():
    """Validation photos on which ORB finds >= 95 % of the budget, the same ones for every
    method; a budget no photo reaches falls back to the photos where ORB finds the most."""
    from clidd_ros.report import SHARED_VAL_IMAGES

    if not SHARED_VAL_IMAGES.is_dir():
        pytest.skip("../shared/data/images/val is absent")
    from clidd_ros.evaluation.methods import opencv_method

    chosen = bench_extract.benchmark_images(None, 1024)
    assert 1 <= len(chosen.images) <= bench_extract.FAIR_IMAGES
    detect = opencv_method("ORB", 1024).detect
    assert all(image.shape == (480, 640, 3) for image in chosen.images)
    assert all(len(detect(image)[0]) >= 0.95 * 1024 for image in chosen.images)
    assert "on which ORB finds >= 95% of 1024" in chosen.source
    unreachable = bench_extract.benchmark_images(None, 10**6)
    assert "ORB finds at most" in unreachable.source
    image = bench_extract.cycling(chosen.images)
    assert [image() is chosen.images[i % len(chosen.images)] for i in range(10)] == [True] * 10


def test_target_and_list_parsing():
    assert bench_extract.parse_targets("cpu/torch,cuda") == [("cpu", "torch"), ("cuda", "auto")]
    assert bench_extract.parse_targets("auto")[0] == ("cpu", "torch")
    assert parse_int_list("1024, 4096") == [1024, 4096]
    for bad in ("", "10,x", "0"):
        with pytest.raises(ValueError):
            parse_int_list(bad)


def test_plots_are_written(tmp_path):
    rows = [{**_row(m, f, k), "backend": "torch"} for m, f in (("CLIDD-A48", 50.0),
                                                              ("ORB", 80.0))
            for k in (1024, 4096)]
    bench_extract.plot_throughput(rows, tmp_path / "t.png")
    accuracy = [{"method": "ORB", "dataset": "synthetic", "setting": "default", "MHA@3": "40"}]
    assert bench_extract.plot_accuracy_vs_fps(rows, accuracy, tmp_path / "a.png")
    assert not bench_extract.plot_accuracy_vs_fps(rows, [], tmp_path / "none.png")
    assert (tmp_path / "t.png").stat().st_size > 0 and (tmp_path / "a.png").stat().st_size > 0
    assert not (tmp_path / "none.png").exists()


def test_end_to_end_tiny_run(tmp_path, capsys):
    assert "all" in SUBCOMMANDS
    args = build_parser().parse_args([
        "extract", "--out", str(tmp_path), "--variants", "A48", "--keypoints", "64",
        "--repeat", "2", "--row-seconds", "0", "--baselines", "ORB", "--devices", "cpu/torch"])
    assert bench_extract.run(args) == 0
    with open(tmp_path / "extract.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert [r["method"] for r in rows] == ["CLIDD-A48", "ORB"]
    a48, orb = rows
    assert a48["weights"] in ("shipped", "random") and int(a48["runs"]) == 2
    assert float(a48["keypoints_mean"]) <= 64
    assert all(float(a48[f"{s}_ms"]) >= 0 for s in bench_extract.STAGES)
    assert float(a48["peak_mib"]) > 0 and int(a48["params"]) == 4252
    assert orb["backbone_ms"] == "" and orb["peak_mib"] == ""
    report = (tmp_path / "extract.md").read_text()
    assert "| CLIDD-A48 | cpu/torch |" in report and "Bars" in report
    assert (tmp_path / "flops.csv").is_file()
    assert (tmp_path / "throughput_vs_keypoints.png").is_file()
    assert "accuracy_vs_fps.png not drawn" in report
    assert "wrote" in capsys.readouterr().out


def test_bad_arguments_are_clear_errors(tmp_path, capsys):
    assert main(["extract", "--out", str(tmp_path), "--baselines", "FAST", "--variants", "A48",
                 "--keypoints", "32", "--repeat", "1", "--row-seconds", "0", "--no-flops",
                 "--devices", "cpu/torch"]) == 2
    assert "clidd-bench extract: unknown baseline 'FAST'" in capsys.readouterr().err
