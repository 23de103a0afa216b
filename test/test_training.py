"""Training losses against their definitions, the pair generator, and a short real run."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from clidd_ros.model.weights import WeightsError, sha256_of
from clidd_ros.training.data import HomographyRanges, make_pair, random_homography, warp_points
from clidd_ros.training.losses import (
    dual_softmax_loss,
    orthogonal_procrustes_loss,
    procrustes_targets,
    unfold_softmax_loss,
)


def test_dual_softmax_loss_matches_definition():
    torch.manual_seed(0)
    a = F.normalize(torch.randn(50, 16), dim=1)
    b = F.normalize(a + 0.3 * torch.randn(50, 16), dim=1)
    visible = torch.rand(50) > 0.2
    s = 20.0 * a[visible] @ b[visible].t()
    p = s.softmax(dim=1) * s.softmax(dim=0)
    expected = -torch.log(p.diagonal()).mean()
    assert torch.allclose(dual_softmax_loss(a, b, visible), expected, atol=1e-5)
    assert dual_softmax_loss(a, a, visible) < dual_softmax_loss(a, b, visible)


def test_procrustes_loss_is_zero_for_a_rotated_low_rank_teacher():
    torch.manual_seed(1)
    teacher = F.normalize(torch.randn(400, 128), dim=1)
    target = procrustes_targets(teacher, 48)
    rotation, _ = torch.linalg.qr(torch.randn(48, 48))
    aligned_student = target @ rotation
    assert orthogonal_procrustes_loss(aligned_student, teacher) < 1e-8
    random_student = F.normalize(torch.randn(400, 48), dim=1)
    assert orthogonal_procrustes_loss(random_student, teacher) > 0.1


def test_unfold_softmax_prefers_peaks_at_teacher_keypoints():
    keypoints = torch.tensor([[10.0, 12.0], [30.0, 40.0], [50.0, 7.0]])
    flat = torch.zeros(1, 1, 64, 64)
    peaked = torch.full((1, 1, 64, 64), -10.0)
    for x, y in keypoints.long().tolist():
        peaked[0, 0, y, x] = 6.0
    wrong = torch.full((1, 1, 64, 64), -10.0)
    wrong[0, 0, 20, 20] = 6.0
    loss_flat = unfold_softmax_loss(flat, [keypoints])
    loss_peaked = unfold_softmax_loss(peaked, [keypoints])
    assert loss_peaked < 0.1 < loss_flat
    assert unfold_softmax_loss(wrong, [keypoints]) > loss_peaked


def test_pairs_warp_keypoints_consistently():
    rng = np.random.default_rng(0)
    crop = (rng.random((128, 128, 3)) * 255).astype(np.uint8)
    crop[40:60, 70:90] = 255
    corner = np.array([[70.0, 40.0]], np.float32)
    _, image_b, kps_b, visible, homography = make_pair(crop, corner, HomographyRanges(), rng)
    assert image_b.shape == crop.shape and image_b.dtype == np.uint8
    np.testing.assert_allclose(kps_b, warp_points(corner, homography), atol=1e-4)
    identity = random_homography(128, HomographyRanges(0, (1, 1), 0, 0, 0, 0), rng)
    np.testing.assert_allclose(identity, np.eye(3), atol=1e-9)


@pytest.mark.slow
def test_short_training_run_reduces_loss_and_exports_loadable_weights(tmp_path):
    from clidd_ros import Extractor
    from clidd_ros.training.trainer import TrainConfig, train

    rng = np.random.default_rng(0)
    crops, counts, keypoints, descriptors = [], [], [], []
    for _ in range(4):  # synthetic crops with blob-like structure; keypoints at the blobs
        crop = np.zeros((64, 64, 3), np.uint8)
        points = rng.uniform(8, 56, (40, 2)).astype(np.float32)
        for x, y in points.astype(int):
            crop[y - 2:y + 3, x - 2:x + 3] = rng.integers(80, 255, 3)
        crops.append(crop)
        counts.append(len(points))
        keypoints.append(points)
        descriptors.append(F.normalize(torch.randn(40, 128), dim=1).numpy().astype(np.float16))
    cache = tmp_path / "cache.npz"
    np.savez(cache, crops=np.stack(crops), counts=np.array(counts),
             keypoints=np.concatenate(keypoints), descriptors=np.concatenate(descriptors),
             crop_size=64, seed=0)
    out = tmp_path / "run"
    cfg = TrainConfig(variant="A48", cache=str(cache), out=str(out), iterations=60,
                      batch_size=2, checkpoint_every=30, threads=1)
    exported = train(cfg)
    log = np.genfromtxt(out / "log.csv", delimiter=",", names=True)
    assert len(log) == 60
    assert log["us"][-10:].mean() < log["us"][:10].mean()
    assert (out / "loss_curve.png").stat().st_size > 0
    extractor = Extractor("A48", weights=exported, device="cpu")
    assert extractor(crops[0]).descriptors.shape[1] == 48
    # Resuming continues from the checkpoint instead of starting over.
    cfg.iterations = 70
    train(cfg, resume=True)
    assert len(np.genfromtxt(out / "log.csv", delimiter=",", names=True)) == 70
    # --init: a new run (fresh log and lr schedule) from the exported weights starts where
    # the first run ended, not where a random network starts.
    tuned = TrainConfig(variant="A48", cache=str(cache), out=str(tmp_path / "tuned"),
                        iterations=5, batch_size=2, lr=1e-4, threads=1)
    train(tuned, init=exported)
    tuned_log = np.genfromtxt(tmp_path / "tuned" / "log.csv", delimiter=",", names=True)
    assert len(tuned_log) == 5 and tuned_log["lr"][0] == pytest.approx(1e-4)
    assert tuned_log["us"][0] < log["us"][:5].mean()
    summary = json.loads((tmp_path / "tuned" / "summary.json").read_text())
    assert summary["init"] == {"path": str(exported), "sha256": sha256_of(exported)}
    with pytest.raises(WeightsError, match="does not fit N64"):
        train(TrainConfig(variant="N64", cache=str(cache), out=str(tmp_path / "wrong"),
                          iterations=1, batch_size=2, threads=1), init=exported)


def test_train_cli_refuses_init_with_resume_and_missing_init(tmp_path, capsys):
    from clidd_ros.tools.train_cli import main

    base = ["--variant", "A48", "--images", str(tmp_path), "--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as exit_info:
        main([*base, "--init", str(tmp_path / "none.pt")])
    assert exit_info.value.code == 2 and "--init: no such file" in capsys.readouterr().err
    (tmp_path / "w.pt").write_bytes(b"")
    with pytest.raises(SystemExit):
        main([*base, "--init", str(tmp_path / "w.pt"), "--resume"])
    assert "give one of them" in capsys.readouterr().err


def test_teacher_loads_and_detects(shared_dir):
    from clidd_ros.training.data import list_images, load_rgb
    from clidd_ros.training.teacher import load_aliked, run_teacher

    teacher = load_aliked(shared_dir / "weights/teacher/aliked-n32.pth", max_keypoints=256)
    image = load_rgb(list_images(shared_dir / "data/images/val")[0])[:256, :256]
    kps, desc = run_teacher(teacher, np.ascontiguousarray(image))
    assert 0 < len(kps) <= 256 and desc.shape == (len(kps), 128)
    assert (kps >= 0).all() and (kps[:, 0] <= image.shape[1] - 1).all()
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-4)


def test_ship_weights_records_hash_metrics_and_what_a_fine_tune_started_from(tmp_path,
                                                                            monkeypatch):
    from clidd_ros.model import weights
    from clidd_ros.tools import ship_weights

    shipped = tmp_path / "weights"
    shipped.mkdir()
    monkeypatch.setattr(weights, "WEIGHTS_DIR", shipped)
    monkeypatch.setattr(ship_weights, "WEIGHTS_DIR", shipped)
    monkeypatch.setattr(ship_weights, "MANIFEST", shipped / "manifest.json")
    run = tmp_path / "runs" / "A48"
    run.mkdir(parents=True)
    exported = run / "A48.pt"
    exported.write_bytes(b"weights of the fine-tuned run")
    start_hash = "ab" * 32
    (shipped / "manifest.json").write_text(json.dumps({"variants": {"A48": {
        "sha256": start_hash, "iterations": 11709, "wall_time_s": 3000.1}}}))
    (run / "summary.json").write_text(json.dumps({
        "iterations": 500, "wall_time_s": 60.0, "machine": "x86_64 1 threads",
        "final_losses": {"loss": 1.0}, "config": {"variant": "A48"},
        "init": {"path": "runs/init/A48.pt", "sha256": start_hash}}))
    metrics = tmp_path / "results.json"
    metrics.write_text(json.dumps([{"method": "CLIDD-A48", "MHA@3": 97.0},
                                   {"method": "CLIDD-A48 subpixel", "MHA@3": 1.0}]))
    assert ship_weights.main([str(tmp_path / "runs"), "A48", "--metrics", str(metrics)]) == 0
    entry = json.loads((shipped / "manifest.json").read_text())["variants"]["A48"]
    assert (shipped / "A48.pt").read_bytes() == exported.read_bytes()
    assert entry["sha256"] == sha256_of(exported) and entry["iterations"] == 500
    assert entry["metrics"] == {"MHA@3": 97.0}
    assert entry["fine_tuned_from"] == {"sha256": start_hash, "iterations": 11709,
                                        "wall_time_s": 3000.1}
    # Shipped again with fresh metrics: the same file, so the same origin.
    metrics.write_text(json.dumps([{"method": "CLIDD-A48", "MHA@3": 98.0}]))
    assert ship_weights.main([str(tmp_path / "runs"), "A48", "--metrics", str(metrics)]) == 0
    again = json.loads((shipped / "manifest.json").read_text())["variants"]["A48"]
    assert again["metrics"] == {"MHA@3": 98.0}
    assert again["fine_tuned_from"] == entry["fine_tuned_from"]
