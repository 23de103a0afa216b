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


