"""`clidd-eval vo`: the VO front end on bags/textured_room (ground truth) and ../shared."""
from __future__ import annotations

import json

import pytest

from clidd_ros.evaluation import vo as vo_eval
from clidd_ros.tools import eval_vo
from clidd_ros.vo import VOSettings


def test_textured_room_bars_with_shipped_a48():
    if not vo_eval.shipped_weights_available("A48"):
        pytest.skip("no shipped A48 weights in clidd_ros/weights/manifest.json yet")
    from clidd_ros.evaluation.methods import clidd_method, opencv_method

    # Pooled over 9 RANSAC draws: on these 29 short steps one draw moves the direction median
    # by degrees (the A48 shipped until 2026-12-21 had 4.36 in match order, 5.8-8.3 in the 8
    # other orders, 6.25 pooled), so the bar is on the pooled median, at the level of the
    # file accepted under the earlier single-draw bar (5 degrees), and at most a third of ORB's.
    frames = vo_eval.read_bag(vo_eval.DEFAULT_BAG)
    trials = 9
    a48 = vo_eval.evaluate(clidd_method("A48", subpixel=True), frames, VOSettings(), trials)
    orb = vo_eval.evaluate(opencv_method("ORB"), frames, VOSettings(), trials)
    print("\n".join(vo_eval.format_table([a48, orb])))
    assert a48.pairs == len(frames.images) - 1 == orb.pairs
    assert a48.trials == trials
    assert a48.failures == 0, a48.failure_reasons
    assert a48.rotation_median <= 0.5
    assert a48.direction_median <= 6.5
    assert a48.direction_median <= orb.direction_median / 3


def test_ransac_trials_pool_other_orders_of_the_same_matches():
    from clidd_ros.evaluation.methods import opencv_method

    frames = vo_eval.read_bag(vo_eval.DEFAULT_BAG)
    frames.images, frames.headers, frames.truth = (frames.images[:6], frames.headers[:6],
                                                   frames.truth[:6])
    orb = opencv_method("ORB")
    one = vo_eval.evaluate(orb, frames, VOSettings())
    again = vo_eval.evaluate(orb, frames, VOSettings())
    pooled = vo_eval.evaluate(orb, frames, VOSettings(), trials=4)
    assert (one.pairs, one.trials, pooled.pairs, pooled.trials) == (5, 1, 5, 4)
    assert one.direction_median == again.direction_median  # one order: deterministic
    assert pooled.trajectory == one.trajectory  # the first trial runs in match order
    # Other orders give USAC other samples: the pooled errors are not four copies of one run.
    assert (pooled.direction_median, pooled.direction_p90) != (one.direction_median,
                                                              one.direction_p90)
    with pytest.raises(ValueError, match="trials"):
        vo_eval.evaluate(orb, frames, VOSettings(), trials=0)


def test_cli_on_the_bag_writes_table_json_and_plot(tmp_path, capsys):
    code = eval_vo.main(["--methods", "ORB", "--max-frames", "6", "--no-sequences",
                         "--out", str(tmp_path)])
    assert code == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "textured_room" in out and "ORB" in out
    # a progress bar on stderr while it runs (frames x methods), none with --no-progress
    assert "vo: 100%" in captured.err and "6/6" in captured.err and "vo:" not in out
    assert eval_vo.main(["--methods", "ORB", "--max-frames", "2", "--no-sequences",
                         "--no-progress", "--out", str(tmp_path / "quiet")]) == 0
    assert "vo:" not in capsys.readouterr().err
    rows = json.loads((tmp_path / "results.json").read_text())
    assert [(r["source"], r["method"], r["pairs"]) for r in rows] == [("textured_room", "ORB", 5)]
    assert rows[0]["rotation_median"] < 5.0  # a sanity bound; the bars are for CLIDD
    assert (tmp_path / "textured_room_trajectory.png").stat().st_size > 10_000


def test_cli_skips_clidd_rows_without_weights_and_refuses_unknown_methods(tmp_path, capsys,
                                                                           weights_folder):
    assert not vo_eval.shipped_weights_available("U128")
    assert eval_vo.main(["--methods", "U128", "--no-sequences", "--out", str(tmp_path)]) == 0
    assert "CLIDD-U128: no shipped weights" in capsys.readouterr().out
    assert eval_vo.main(["--methods", "FAST", "--out", str(tmp_path)]) == 2
    assert "unknown method 'FAST'" in capsys.readouterr().err


@pytest.mark.shared
def test_cli_on_shared_sequences_reports_inliers(shared_dir, tmp_path):
    sequences = shared_dir / "data" / "sequences"
    if not sequences.is_dir():
        pytest.skip(f"{sequences} is absent")
    code = eval_vo.main(["--methods", "ORB", "--max-frames", "3", "--bag", "bags/textured_room",
                         "--sequences", str(sequences), "--out", str(tmp_path)])
    assert code == 0
    rows = {r["source"]: r for r in json.loads((tmp_path / "results.json").read_text())}
    for name in ("kitti_000100", "tum_fr2_desk"):
        assert rows[name]["pairs"] == 2 and rows[name]["failures"] == 0
        assert rows[name]["inliers"] > 50 and 0 < rows[name]["inlier_ratio"] <= 1
