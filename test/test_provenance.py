"""Provenance of trained weights: the teacher cache records its images, a run refuses a cache
of other images, and the manifest attaches real-pair metrics only to the file measured."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from clidd_ros.model.weights import sha256_of
from clidd_ros.render import procedural_texture
from clidd_ros.training.teacher import (
    CacheMismatch,
    build_cache,
    cache_provenance,
    check_cache,
    image_list_sha256,
)


@pytest.fixture
def photos(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for seed in range(3):
        cv2.imwrite(str(folder / f"{seed}.png"), procedural_texture(160, 160, seed))
    return folder


@pytest.fixture
def teacher(shared_dir):
    path = shared_dir / "weights/teacher/aliked-n32.pth"
    if not path.is_file():
        pytest.skip("teacher weights are absent")
    return path


def test_cache_records_its_images_and_refuses_others(tmp_path, photos, teacher):
    cache = build_cache(photos, teacher, tmp_path / "cache.npz", crop_size=128,
                        crops_per_image=1, seed=0)
    record = check_cache(cache, photos)
    assert record["images"] == str(photos.resolve()) and record["image_count"] == 3
    assert record["images_sha256"] == image_list_sha256(photos)
    assert record["teacher_sha256"] == sha256_of(teacher) and record["crop_size"] == 128
    assert record["sha256"] == sha256_of(cache) and record["crops"] >= 1
    cv2.imwrite(str(photos / "3.png"), procedural_texture(160, 160, 3))
    with pytest.raises(CacheMismatch, match="was built from .*photos .*3 files"):
        check_cache(cache, photos)


def test_a_cache_without_records_is_refused_and_a_run_keeps_its_records(tmp_path, photos):
    from clidd_ros.training.trainer import TrainConfig, train

    old = tmp_path / "old.npz"
    rng = np.random.default_rng(0)
    np.savez(old, crops=procedural_texture(64, 64, 1)[None], counts=np.array([20]),
             keypoints=rng.uniform(8, 56, (20, 2)).astype(np.float32),
             descriptors=rng.normal(size=(20, 128)).astype(np.float16), crop_size=64, seed=0)
    with pytest.raises(CacheMismatch, match="does not record which images"):
        train(TrainConfig(variant="S64", cache=str(old), out=str(tmp_path / "run"),
                          images=str(photos), iterations=1, batch_size=1, threads=1))
    # without an image folder to check against, the run still records what it used
    train(TrainConfig(variant="S64", cache=str(old), out=str(tmp_path / "run"),
                      iterations=1, batch_size=1, threads=1))
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert config["data"] == summary["data"] == [cache_provenance(old)]
    assert config["data"][0]["sha256"] == sha256_of(old)


def test_ship_weights_attaches_real_metrics_only_to_the_measured_file(tmp_path, monkeypatch):
    from clidd_ros.tools import ship_weights

    shipped = tmp_path / "weights"
    shipped.mkdir()
    monkeypatch.setattr(ship_weights, "WEIGHTS_DIR", shipped)
    monkeypatch.setattr(ship_weights, "MANIFEST", shipped / "manifest.json")
    from clidd_ros.model import weights
    monkeypatch.setattr(weights, "WEIGHTS_DIR", shipped)
    run = tmp_path / "runs" / "M64"
    run.mkdir(parents=True)
    (run / "M64.pt").write_bytes(b"new M64 weights")
    data = [{"file": "cache/a.npz", "sha256": "cd" * 32, "images": "/photos",
             "images_sha256": "ef" * 32}]
    (run / "summary.json").write_text(json.dumps({
        "iterations": 10, "wall_time_s": 5.0, "machine": "x86_64 1 threads",
        "final_losses": {}, "config": {"variant": "M64"}, "data": data}))
    new_sha = sha256_of(run / "M64.pt")
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps([
        {"method": "CLIDD-M64 (M64.pt)", "matcher": "mnn", "weights_sha256": new_sha,
         "keypoints": "subpixel", "AUC@5": 63.0, "AUC@10": 77.0, "AUC@20": 85.0,
         "pairs": 185, "scenes": {"a": {"AUC@10": 70.0}, "b": {"AUC@10": 80.0}},
         "AUC@10_leave_one_scene_out": {"a": 80.0, "b": 70.0}},
        {"method": "CLIDD-M64 (M64.pt) integer", "matcher": "mnn", "weights_sha256": new_sha,
         "keypoints": "integer", "AUC@10": 3.0},
        {"method": "CLIDD-M64", "matcher": "mnn", "weights_sha256": "00" * 32,
         "keypoints": "subpixel", "AUC@10": 1.0},
        {"method": "CLIDD-M64 (M64.pt)", "matcher": "dual_softmax", "weights_sha256": new_sha,
         "keypoints": "subpixel", "AUC@10": 2.0}]))
    assert ship_weights.main([str(tmp_path / "runs"), "M64", "--real-pose", str(pose)]) == 0
    entry = json.loads((shipped / "manifest.json").read_text())["variants"]["M64"]
    assert entry["training_data"] == {"caches": data}
    real = entry["real_metrics"]["pose"]
    assert (real["AUC@10"], real["per_scene_AUC@10"]) == (77.0, {"a": 70.0, "b": 80.0})
    assert real["AUC@10_leave_one_scene_out"] == {"a": 80.0, "b": 70.0}
    assert "185 real pairs" in real["protocol"] and "sub-pixel keypoints" in real["protocol"]
    # Results written before rows had a keypoints field name only their sub-pixel rows.
    legacy = tmp_path / "legacy_pose.json"
    legacy.write_text(json.dumps([
        {"method": "CLIDD-M64 (M64.pt)", "matcher": "mnn", "weights_sha256": new_sha,
         "AUC@10": 76.0},
        {"method": "CLIDD-M64 (M64.pt) subpixel", "matcher": "mnn", "weights_sha256": new_sha,
         "AUC@10": 78.0}]))
    for mode, expected in (("integer", 76.0), ("subpixel", 78.0)):
        assert ship_weights.main(["--metrics-only", "M64", "--real-pose", str(legacy),
                                  "--keypoints", mode]) == 0
        recorded = json.loads((shipped / "manifest.json").read_text())["variants"]["M64"]
        assert recorded["real_metrics"]["pose"]["AUC@10"] == expected
    assert ship_weights.main(["--metrics-only", "M64", "--real-pose", str(pose)]) == 0
    # metrics of other weights never land on this entry
    homography = tmp_path / "homography.json"
    homography.write_text(json.dumps([{"method": "CLIDD-M64", "matcher": "mnn",
                                       "weights_sha256": "00" * 32, "MHA@3": 50.0}]))
    assert ship_weights.main(["--metrics-only", "M64", "--real-homography",
                              str(homography)]) == 0
    again = json.loads((shipped / "manifest.json").read_text())["variants"]["M64"]
    assert "homography" not in again["real_metrics"] and again["real_metrics"]["pose"] == real


def test_new_weights_never_inherit_the_validation_metrics_of_the_file_they_replace(
        tmp_path, monkeypatch):
    from clidd_ros.tools import ship_weights

    shipped = tmp_path / "weights"
    shipped.mkdir()
    monkeypatch.setattr(ship_weights, "WEIGHTS_DIR", shipped)
    monkeypatch.setattr(ship_weights, "MANIFEST", shipped / "manifest.json")
    from clidd_ros.model import weights
    monkeypatch.setattr(weights, "WEIGHTS_DIR", shipped)  # never the package's own folder
    (shipped / "manifest.json").write_text(json.dumps({"variants": {"M64": {
        "sha256": "00" * 32, "metrics": {"MHA@3": 90.0}, "metrics_protocol": "old"}}}))
    run = tmp_path / "runs" / "M64"
    run.mkdir(parents=True)
    (run / "M64.pt").write_bytes(b"new M64 weights")
    (run / "summary.json").write_text(json.dumps({
        "iterations": 10, "wall_time_s": 5.0, "machine": "x86_64 1 threads",
        "final_losses": {}, "config": {"variant": "M64"}, "data": []}))
    assert ship_weights.main([str(tmp_path / "runs"), "M64"]) == 0
    entry = json.loads((shipped / "manifest.json").read_text())["variants"]["M64"]
    assert "metrics" not in entry  # the old file's figures are not this file's
    # an evaluation of the shipped file (rows named CLIDD-M64) records them afterwards
    val = tmp_path / "val.json"
    val.write_text(json.dumps([
        {"method": "CLIDD-M64", "keypoints": "subpixel", "MHA@3": 100.0, "corner_errors": [1]},
        {"method": "CLIDD-M64 (other.pt)", "keypoints": "subpixel", "MHA@3": 1.0}]))
    assert ship_weights.main(["--metrics-only", "M64", "--metrics", str(val),
                              "--eval-protocol", "62 pairs"]) == 0
    entry = json.loads((shipped / "manifest.json").read_text())["variants"]["M64"]
    assert entry["metrics"] == {"MHA@3": 100.0} and entry["metrics_protocol"] == "62 pairs"
