"""Rotation cycle consistency (`clidd-eval cycles`): the geometry, the bound it gives on real
estimates against ground truth (bags/textured_room), and the command on a sequence folder."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from bag_helpers import write_room_sequence

from clidd_ros.evaluation import vo as vo_eval
from clidd_ros.evaluation.cycles import (
    FAILED_DEG,
    SequenceCycles,
    cycle_error_deg,
    median_interval,
    paired_median_change,
    sequence_cycles,
    summarise,
    triplets,
    undistorted_pixels,
)
from clidd_ros.tools.eval_cli import main
from clidd_ros.vo import CameraModel, rotation_angle_deg


def rotation(axis, degrees) -> np.ndarray:
    vector = np.asarray(axis, np.float64)
    return cv2.Rodrigues(vector / np.linalg.norm(vector) * np.radians(degrees))[0]


def test_triplets_span_and_count():
    chosen = triplets(6, max_span=3)
    assert all(i < j < last < 6 and last - i <= 3 for i, j, last in chosen)
    # spans 2 (one middle frame) and 3 (two): 4 * 1 + 3 * 2
    assert len(chosen) == 10 == len(set(chosen))
    assert triplets(2) == []


def test_cycle_error_is_zero_for_composed_rotations_and_the_angle_of_a_perturbation():
    r_ij, r_jl = rotation([0.2, 1, 0.1], 7.0), rotation([1, 0, 0.3], 4.0)
    r_il = r_jl @ r_ij
    assert cycle_error_deg(r_ij, r_jl, r_il) == pytest.approx(0.0, abs=1e-5)
    assert cycle_error_deg(r_ij, r_jl, r_il @ rotation([0, 0, 1], 2.0)) == pytest.approx(2.0)
    assert rotation_angle_deg(rotation([1, 1, 0], 30.0)) == pytest.approx(30.0)


def test_undistorted_pixels_invert_the_lens_model():
    camera = np.array([[520.9, 0, 325.1], [0, 521.0, 249.7], [0, 0, 1]])
    distortion = np.array([0.2312, -0.7849, -0.0033, -0.0001, 0.9172])  # freiburg2
    ideal = np.array([[10.0, 12.0], [320.0, 240.0], [600.0, 450.0]])
    rays = cv2.undistortPoints(ideal.reshape(-1, 1, 2), camera, None)
    distorted, _ = cv2.projectPoints(
        np.concatenate([rays.reshape(-1, 2), np.ones((3, 1))], axis=1), np.zeros(3),
        np.zeros(3), camera, distortion)
    back = undistorted_pixels(distorted.reshape(-1, 2), CameraModel(camera, distortion))
    assert np.abs(back - ideal).max() < 0.05
    assert np.array_equal(undistorted_pixels(ideal, CameraModel(camera, np.zeros(5))), ideal)


def test_failed_pairs_count_and_fail_their_triplets():
    chosen = triplets(4, max_span=3)
    good = rotation([0, 1, 0], 1.0)
    rotations = {pair: good for i, j, last in chosen
                 for pair in ((i, j), (j, last), (i, last))}
    rotations[0, 1] = None
    errors = np.array([FAILED_DEG if (i, j) == (0, 1) else 0.0 for i, j, _ in chosen])
    cycles = SequenceCycles("s", chosen, errors, rotations)
    assert (cycles.pairs, cycles.failed_pairs) == (len(rotations), 1)
    summary = summarise(cycles)
    assert summary["failed_pairs"] == 1 and summary["triplets"] == len(chosen)
    low, high = median_interval(cycles)
    assert low <= summary["median_deg"] <= high


def test_cycle_errors_are_bounded_by_the_pairs_errors_against_ground_truth():
    """On the rendered room (exact poses), each triplet's cycle error is at most the sum of
    its three pairs' rotation errors, and the shipped A48's estimates are good ones."""
    from clidd_ros.evaluation.methods import clidd_method

    if not vo_eval.shipped_weights_available("A48"):
        pytest.skip("no shipped A48 weights in clidd_ros/weights/manifest.json yet")
    frames = vo_eval.read_bag(vo_eval.DEFAULT_BAG)
    method = clidd_method("A48")
    cycles = sequence_cycles(method.detect, method.match, frames.name, frames.images[:8],
                             CameraModel.from_camera_info(frames.camera_info), max_span=4)
    assert cycles.failed_pairs == 0

    def truth_error(a, b):  # recoverPose's R maps camera a's points into camera b
        relative = (np.linalg.inv(frames.truth[b]) @ frames.truth[a])[:3, :3]
        return rotation_angle_deg(cycles.rotations[a, b].T @ relative)

    pair_errors = {pair: truth_error(*pair) for pair in cycles.rotations}
    for (i, j, last), error in zip(cycles.triplets, cycles.errors_deg):
        assert error <= pair_errors[i, j] + pair_errors[j, last] + pair_errors[i, last] + 1e-6
    assert np.median(list(pair_errors.values())) < 0.2
    assert np.median(cycles.errors_deg) < 0.3


def test_cli_on_a_sequence_folder(tmp_path, capsys):
    sequence = write_room_sequence(tmp_path / "room", 5)
    out = tmp_path / "out"
    assert main(["cycles", "--root", str(tmp_path), "--baselines", "ORB,SIFT",
                 "--max-keypoints", "1024", "--max-span", "3", "--out", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())
    assert [row["method"] for row in rows] == ["ORB", "SIFT"]
    summary, sift = rows[0]["sequences"]["room"], rows[1]["sequences"]["room"]
    assert summary["triplets"] == len(triplets(5, 3)) == len(summary["errors_deg"])
    assert summary["failed_pairs"] == 0 and summary["median_deg"] < 1.0
    change, low, high = sift["median_change_vs_first_deg"]
    assert change == pytest.approx(sift["median_deg"] - summary["median_deg"], abs=1e-4)
    assert low <= change <= high
    assert "room median" in (out / "results.md").read_text()
    assert "ORB" in capsys.readouterr().out

    assert main(["cycles", "--root", str(tmp_path / "missing"), "--baselines", "ORB"]) == 2
    assert "no image sequence" in capsys.readouterr().err
    for extra in sorted(sequence.glob("*.png"))[2:]:
        extra.unlink()
    assert main(["cycles", "--root", str(sequence), "--baselines", "ORB"]) == 2
    assert "room: 2 frames; a rotation cycle needs at least 3" in capsys.readouterr().err


def test_paired_change_of_medians_on_the_same_triplets():
    frames, span = 10, 4
    count = len(triplets(frames, span))
    rng = np.random.default_rng(3)
    before = rng.uniform(0.2, 0.6, count)
    change, low, high = paired_median_change(before, before + 0.1, frames, span)
    assert change == pytest.approx(0.1) and low == pytest.approx(0.1)
    assert high == pytest.approx(0.1)
    noisy = before + rng.normal(0.0, 0.05, count)
    change, low, high = paired_median_change(before, noisy, frames, span)
    assert low <= change <= high and low < 0.0 < high
    with pytest.raises(ValueError, match="triplets"):
        paired_median_change(before[:-1], before[:-1], frames, span)
