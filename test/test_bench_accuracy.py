"""`clidd-bench accuracy` and `clidd-bench all`'s report, on tiny generated data."""
from __future__ import annotations

import argparse
import csv

import cv2
import numpy as np
import pytest

from clidd_ros.benchmarks import accuracy as bench_accuracy
from clidd_ros.benchmarks import suite
from clidd_ros.tools.bench_cli import main


def procedural_image(height: int = 240, width: int = 320, seed: int = 0) -> np.ndarray:
    """Random rectangles, circles and lines on noise: corners everywhere, no repeats."""
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
                             (0, 0), 2.0)
    for _ in range(60):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.integers(5, 30))
        shape = rng.integers(3)
        if shape == 0:
            cv2.rectangle(image, (x, y), (x + size, y + size // 2 + 3), colour, -1)
        elif shape == 1:
            cv2.circle(image, (x, y), size // 2 + 2, colour, -1)
        else:
            cv2.line(image, (x, y), (x + size, y - size), colour, 2)
    return image


def viewpoint(k: int) -> np.ndarray:
    """A mild, asymmetric homography (rotation, scale, translation, a little perspective)."""
    angle = np.deg2rad(3.0 * k)
    scale = 1.0 - 0.03 * k
    return np.array([[scale * np.cos(angle), -scale * np.sin(angle), 4.0 * k],
                     [scale * np.sin(angle), scale * np.cos(angle), -3.0 * k],
                     [2e-5 * k, 1e-5 * k, 1.0]])


def write_hpatches(root, invert: bool = False):
    """One i_* (photometric changes, identity H) and one v_* (viewpoint H's) sequence."""
    image = procedural_image()
    height, width = image.shape[:2]
    for name in ("i_toy", "v_toy"):
        folder = root / name
        folder.mkdir(parents=True)
        cv2.imwrite(str(folder / "1.ppm"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        for k in range(2, 7):
            if name.startswith("i_"):
                homography = np.eye(3)
                target = np.clip(image.astype(np.float32) * (1 - 0.08 * k) + 5 * k, 0, 255)
                target = target.astype(np.uint8)
            else:
                homography = viewpoint(k)
                target = cv2.warpPerspective(image, homography, (width, height))
            saved = np.linalg.inv(homography) if invert else homography
            np.savetxt(folder / f"H_1_{k}", saved)
            cv2.imwrite(str(folder / f"{k}.ppm"), cv2.cvtColor(target, cv2.COLOR_RGB2BGR))
    return root


def _args(tmp_path, *argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out")
    bench_accuracy.add_arguments(parser)
    return parser.parse_args(["--out", str(tmp_path / "out"), *argv])


def _rows(tmp_path) -> list[dict]:
    with open(tmp_path / "out" / "accuracy.csv") as stream:
        return list(csv.DictReader(stream))


def test_hpatches_layout_reports_i_v_and_all(tmp_path):
    root = write_hpatches(tmp_path / "hpatches")
    args = _args(tmp_path, "--hpatches", str(root), "--images", "none", "--variants", "",
                 "--baselines", "ORB")
    assert bench_accuracy.run(args) == 0
    rows = {r["dataset"]: r for r in _rows(tmp_path)}
    assert set(rows) == {"hpatches-i", "hpatches-v", "hpatches-all"}
    assert [int(rows[d]["pairs"]) for d in ("hpatches-i", "hpatches-v", "hpatches-all")] == \
        [5, 5, 10]
    assert float(rows["hpatches-i"]["MHA@3"]) == 100.0
    assert float(rows["hpatches-v"]["MHA@5"]) >= 80.0
    merged = (float(rows["hpatches-i"]["MHA@5"]) + float(rows["hpatches-v"]["MHA@5"])) / 2
    assert float(rows["hpatches-all"]["MHA@5"]) == pytest.approx(merged)
    assert "| ORB |" in (tmp_path / "out" / "accuracy.md").read_text()


def test_hpatches_homography_direction_matters(tmp_path):
    """H_1_k maps image 1 to image k: files holding the inverse must score badly."""
    root = write_hpatches(tmp_path / "inverted", invert=True)
    args = _args(tmp_path, "--hpatches", str(root), "--images", "none", "--variants", "",
                 "--baselines", "ORB")
    assert bench_accuracy.run(args) == 0
    rows = {r["dataset"]: r for r in _rows(tmp_path)}
    assert float(rows["hpatches-v"]["MHA@3"]) <= 20.0


def test_hpatches_missing_file_is_named(tmp_path):
    root = write_hpatches(tmp_path / "broken")
    (root / "v_toy" / "H_1_4").unlink()
    with pytest.raises(FileNotFoundError, match="v_toy lacks H_1_4"):
        bench_accuracy.hpatches_pairs(root / "v_toy")
    with pytest.raises(FileNotFoundError, match="no HPatches sequences"):
        bench_accuracy.hpatches_sequences(tmp_path)


def test_combine_is_the_pair_weighted_mean():
    a = {"MHA@1": 100.0, "MHA@3": 100.0, "MHA@5": 100.0, "precision@3": 90.0,
         "matches": 100.0, "inliers": 80.0, "pairs": 1}
    b = {"MHA@1": 0.0, "MHA@3": 50.0, "MHA@5": 50.0, "precision@3": 30.0,
         "matches": 40.0, "inliers": 20.0, "pairs": 3}
    merged = bench_accuracy.combine([a, b])
    assert merged["pairs"] == 4
    assert merged["MHA@1"] == 25.0 and merged["MHA@3"] == 62.5 and merged["matches"] == 55.0


def test_synthetic_and_dense_settings(tmp_path, monkeypatch):
    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "a.png"), procedural_image(480, 640, seed=1))
    monkeypatch.setattr("clidd_ros.benchmarks.extract.shipped_available", lambda v: False)
    args = _args(tmp_path, "--images", str(photos), "--variants", "A48,N64", "--baselines", "",
                 "--random-weights", "--dense", "--dense-variants", "A48")
    assert bench_accuracy.run(args) == 0
    rows = _rows(tmp_path)
    settings = [(r["method"], r["setting"], r["keypoints"], r["nms_radius"]) for r in rows]
    assert settings == [("CLIDD-A48", "default", "1024", "2"),
                        ("CLIDD-N64", "default", "1024", "2"),
                        ("CLIDD-A48", "4096 NMS r=2", "4096", "2"),
                        ("CLIDD-A48", "4096 NMS-free", "4096", "0"),
                        ("CLIDD-A48", "10000 NMS-free", "10000", "0")]
    assert all(r["weights"] == "random" and r["dataset"] == "synthetic" for r in rows)


def test_variants_without_shipped_weights_are_skipped_with_a_note(tmp_path, monkeypatch,
                                                                 capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "a.png"), procedural_image(seed=2))
    monkeypatch.setattr("clidd_ros.benchmarks.extract.shipped_available", lambda v: False)
    args = _args(tmp_path, "--images", str(photos), "--variants", "A48", "--baselines", "ORB")
    assert bench_accuracy.run(args) == 0
    assert [r["method"] for r in _rows(tmp_path)] == ["ORB"]
    assert "CLIDD-A48: skipped, no shipped weights" in (tmp_path / "out/accuracy.md").read_text()
    capsys.readouterr()
    assert main(["accuracy", "--out", str(tmp_path / "out"), "--images", "none",
                 "--baselines", "ORB"]) == 2
    assert "clidd-bench accuracy: nothing to evaluate" in capsys.readouterr().err


def test_all_renders_the_benchmarks_page(tmp_path):
    extract_row = {"method": "CLIDD-A48", "family": "CLIDD", "device": "cpu",
                   "backend": "torch", "weights": "random", "keypoints": 1024, "fps": 10.0}
    accuracy_row = {"method": "ORB", "weights": "", "dataset": "synthetic",
                    "setting": "default", "keypoints": 1024, "MHA@3": 50.0, "pairs": 3}
    page = suite.render(tmp_path / "docs/benchmarks.md", tmp_path / "docs/bench",
                            "clidd-bench all --out docs/bench", ["CPU: test"], 90.0,
                            {"rows": [accuracy_row], "notes": ["a note"]},
                            {"rows": [extract_row], "flops": [], "bars": ["bar line"],
                             "notes": [], "accuracy_plot": True})
    for text in ("## Machine and command", "`clidd-bench all --out docs/bench` (1.5 min)",
                 "- CPU: test", "| CLIDD-A48 | cpu/torch | random |", "| ORB |",
                 "](bench/throughput_vs_keypoints.png)", "](bench/accuracy_vs_fps.png)",
                 "- bar line", "- a note", "random weights"):
        assert text in page, text
