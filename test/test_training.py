"""Training losses against their definitions, the pair generator, and a short real run."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from clidd_ros.model.postprocess import soft_argmax_refine
from clidd_ros.model.weights import WeightsError, sha256_of
from clidd_ros.training.data import HomographyRanges, make_pair, random_homography, warp_points
from clidd_ros.training.losses import (
    TEMPERATURE,
    dual_softmax_loss,
    orthogonal_procrustes_loss,
    procrustes_targets,
    similarity_distillation_loss,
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

    cache = _blob_cache(tmp_path / "cache.npz")  # synthetic crops, keypoints at the blobs
    crops = np.load(cache)["crops"]
    out = tmp_path / "run"
    # "auto": the CPU here, the GPU where one is visible, so a GPU machine runs this test there
    cfg = TrainConfig(variant="A48", cache=str(cache), out=str(out), iterations=60,
                      batch_size=2, checkpoint_every=30, threads=1, device="auto")
    exported = train(cfg)
    log = np.genfromtxt(out / "log.csv", delimiter=",", names=True)
    assert len(log) == 60
    assert log["us"][-10:].mean() < log["us"][:10].mean()
    assert (out / "loss_curve.png").stat().st_size > 0
    device = json.loads((out / "summary.json").read_text())["device"]
    assert device == (torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu")
    # The exported file holds CPU tensors whatever the device trained on.
    assert {v.device.type for v in torch.load(exported, weights_only=True).values()} == {"cpu"}
    extractor = Extractor("A48", weights=exported, device="cpu")
    assert extractor(crops[0]).descriptors.shape[1] == 48
    # Resuming continues from the checkpoint instead of starting over.
    cfg.iterations = 70
    train(cfg, resume=True)
    assert len(np.genfromtxt(out / "log.csv", delimiter=",", names=True)) == 70
    # --init: a new run (fresh log and lr schedule) from the exported weights starts where
    # the first run ended, not where a random network starts.
    tuned = TrainConfig(variant="A48", cache=str(cache), out=str(tmp_path / "tuned"),
                        iterations=5, batch_size=2, lr=1e-4, threads=1, warmup_iterations=0)
    train(tuned, init=exported)
    tuned_log = np.genfromtxt(tmp_path / "tuned" / "log.csv", delimiter=",", names=True)
    assert len(tuned_log) == 5 and tuned_log["lr"][0] == pytest.approx(1e-4)
    assert tuned_log["us"][0] < log["us"][:5].mean()
    summary = json.loads((tmp_path / "tuned" / "summary.json").read_text())
    assert summary["init"] == {"path": str(exported), "sha256": sha256_of(exported)}
    with pytest.raises(WeightsError, match="this is an A48 checkpoint, not N64"):
        train(TrainConfig(variant="N64", cache=str(cache), out=str(tmp_path / "wrong"),
                          iterations=1, batch_size=2, threads=1), init=exported)
    # Distillation from the trained A48 (48-D) into an N64 (64-D): the KD term is logged,
    # is what the loss adds, and the reference file is on record.
    distilled = TrainConfig(variant="N64", cache=str(cache), out=str(tmp_path / "kd"),
                            iterations=3, batch_size=2, threads=1,
                            distil_from=f"A48={exported}", distil_weight=2.0)
    train(distilled)
    kd_log = np.genfromtxt(tmp_path / "kd" / "log.csv", delimiter=",", names=True)
    assert (kd_log["kd"] > 0).all()
    assert kd_log["loss"] == pytest.approx(0.1 * kd_log["ds"] + kd_log["op"] + kd_log["us"]
                                           + 2.0 * kd_log["kd"], abs=1e-3)  # N64: 0.1/1/1
    summary = json.loads((tmp_path / "kd" / "summary.json").read_text())
    assert {"distilled_from": {"variant": "A48", "path": str(exported),
                               "sha256": sha256_of(exported)}} in summary["data"]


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
    with pytest.raises(SystemExit):
        main([*base, "--device", "tpu"])
    assert "--device: device must be 'auto', 'cpu' or 'cuda[:N]', got 'tpu'" in \
        capsys.readouterr().err
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit):
            main([*base, "--device", "cuda"])
        assert "--device: device='cuda' requested but CUDA is not available" in \
            capsys.readouterr().err


def test_teacher_loads_and_detects(shared_dir):
    from clidd_ros.training.data import list_images, load_rgb
    from clidd_ros.training.teacher import load_aliked, run_teacher

    teacher = load_aliked(shared_dir / "weights/teacher/aliked-n32.pth", max_keypoints=256)
    image = load_rgb(list_images(shared_dir / "data/images/val")[0])[:256, :256]
    kps, desc = run_teacher(teacher, np.ascontiguousarray(image))
    assert 0 < len(kps) <= 256 and desc.shape == (len(kps), 128)
    assert (kps >= 0).all() and (kps[:, 0] <= image.shape[1] - 1).all()
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-4)


# ----------------------------------------------------------------------------- known answers
# Each loss term on inputs whose value follows from the formula by hand, so that a wrong sign,
# transpose, mask or temperature in any one term fails here even when the total still falls.

@pytest.mark.parametrize("temperature", [TEMPERATURE, 2.0])
def test_dual_softmax_reaches_its_analytic_minimum_on_identical_orthonormal_descriptors(
        temperature):
    # S = I: every row and column holds one exp(t) and n - 1 ones.
    n = 16
    a = torch.eye(n, dtype=torch.float64)
    visible = torch.ones(n, dtype=torch.bool)
    expected = 2 * math.log1p((n - 1) * math.exp(-temperature))
    loss = dual_softmax_loss(a, a, visible, temperature=temperature)
    assert loss.item() == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # A derangement: each diagonal entry is 0 and the exp(t) sits elsewhere in its row/column.
    shuffled = a[torch.roll(torch.arange(n), 1)]
    expected = 2 * math.log(math.exp(temperature) + n - 1)
    assert dual_softmax_loss(a, shuffled, visible, temperature=temperature).item() == \
        pytest.approx(expected, rel=1e-9)


def test_dual_softmax_ignores_invisible_points():
    n = 16
    a = torch.eye(n, dtype=torch.float64)
    b = a.clone()
    visible = torch.arange(n) % 2 == 0
    b[~visible] = a[0]  # invisible rows point at a visible one: they must not compete
    expected = 2 * math.log1p((visible.sum().item() - 1) * math.exp(-TEMPERATURE))
    assert dual_softmax_loss(a, b, visible).item() == pytest.approx(expected, rel=1e-9)


def _unit_perpendicular(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    noise = torch.randn(x.shape, generator=generator)
    return F.normalize(noise - (noise * x).sum(1, keepdim=True) * x, dim=1)


def test_procrustes_recovers_a_known_rotation_and_scores_the_remaining_angle():
    generator = torch.Generator().manual_seed(3)
    teacher = F.normalize(torch.randn(2000, 64, generator=generator), dim=1)
    target = procrustes_targets(teacher, 16)
    rotation, _ = torch.linalg.qr(torch.randn(16, 16, generator=generator))
    aligned = target @ rotation  # loss 0: test_procrustes_loss_is_zero_for_a_rotated_...
    # Every student row at 60 degrees from its rotated target: cosine 1/2 once the rotation is
    # found, so (1 - 1/2)^2; random perpendicular parts let a fitted rotation gain only a little.
    tilted = 0.5 * aligned + math.sqrt(0.75) * _unit_perpendicular(aligned, generator)
    assert orthogonal_procrustes_loss(tilted, teacher).item() == pytest.approx(0.25, rel=0.05)
    # Unrelated unit vectors: cosines near 0, so the loss just under 1 (0.91 measured: what a
    # rotation fitted to noise gains).
    unrelated = F.normalize(torch.randn(2000, 16, generator=generator), dim=1)
    assert 0.8 < orthogonal_procrustes_loss(unrelated, teacher).item() < 1.0


def test_procrustes_target_of_a_full_rank_teacher_is_a_rotation_of_it():
    generator = torch.Generator().manual_seed(4)
    teacher = F.normalize(torch.randn(300, 16, generator=generator), dim=1)
    target = procrustes_targets(teacher, 16)
    gram = lambda x: x @ x.t()  # noqa: E731 - a rotation keeps every pairwise cosine
    torch.testing.assert_close(gram(target), gram(teacher))
    assert orthogonal_procrustes_loss(teacher, teacher).item() < 1e-8


def _peaked_logits(keypoints: list[tuple[int, int]], peak: float, size: int = 32
                   ) -> torch.Tensor:
    logits = torch.full((1, 1, size, size), -1e4, dtype=torch.float64)
    for x, y in keypoints:
        logits[0, 0, y, x] = peak
    return logits


def test_unfold_softmax_known_values():
    cells = (32 // 8) ** 2
    # One keypoint in each of three cells (x != y, so a swapped axis misses them), the logit
    # peak on exactly those pixels: those cells cost log(1 + exp(-peak)), empty ones ~0.
    pixels = [(3, 1), (12, 5), (29, 22)]
    keypoints = torch.tensor(pixels, dtype=torch.float64) + torch.tensor([0.4, -0.3])
    loss = unfold_softmax_loss(_peaked_logits(pixels, 10.0), [keypoints])
    assert loss.item() == pytest.approx(3 / cells * math.log1p(math.exp(-10.0)), rel=1e-6)
    swapped = [(y, x) for x, y in pixels]
    assert unfold_softmax_loss(_peaked_logits(swapped, 10.0), [keypoints]).item() > 1000
    # A flat map: every window is uniform over 64 pixels and the dustbin, whatever the target.
    flat = torch.zeros(1, 1, 32, 32, dtype=torch.float64)
    assert unfold_softmax_loss(flat, [keypoints]).item() == pytest.approx(math.log(65))
    # Two keypoints in one cell share the target: log 2 at best, reached with equal peaks.
    pair = [(1, 1), (6, 6)]
    loss = unfold_softmax_loss(_peaked_logits(pair, 30.0),
                               [torch.tensor(pair, dtype=torch.float64)])
    assert loss.item() == pytest.approx(math.log(2) / cells, rel=1e-6)


def _fitted_logits(keypoints: torch.Tensor, target: str, steps: int = 300) -> torch.Tensor:
    """A free 32x32 logit map fitted to ``keypoints`` by the detection loss alone."""
    logits = torch.zeros(1, 1, 32, 32, dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.Adam([logits], lr=0.5)
    for _ in range(steps):
        optimizer.zero_grad()
        unfold_softmax_loss(logits, [keypoints], target=target).backward()
        optimizer.step()
    return logits.detach()[0, 0]


def test_bilinear_detection_target_teaches_the_subpixel_position():
    # Keypoints between pixels, one inside a cell and one across a cell border (x 7.6 lies
    # between pixels 7 and 8 of two windows). Fitted to the bilinear target, the inference
    # refinement (soft-argmax around the integer peak) finds them within 0.1 px; fitted to
    # the rounded target it returns the pixel, 0.3-0.45 px off.
    keypoints = torch.tensor([[17.3, 12.6], [7.6, 25.2]], dtype=torch.float64)
    for target, tolerance in (("bilinear", 0.1), ("nearest", None)):
        logits = _fitted_logits(keypoints, target)
        peaks = keypoints.round()
        refined = soft_argmax_refine(logits, peaks, radius=2)
        error = (refined - keypoints).norm(dim=1)
        if tolerance is not None:
            assert error.max() < tolerance, (target, refined)
        else:
            assert error.min() > 0.3, (target, refined)
    # Exact values: a keypoint a quarter pixel right of a pixel centre targets 3/4 and 1/4.
    logits = torch.full((1, 1, 16, 16), -30.0, dtype=torch.float64)
    logits[0, 0, 4, 4], logits[0, 0, 4, 5] = 30.0 + math.log(3.0), 30.0
    loss = unfold_softmax_loss(logits, [torch.tensor([[4.25, 4.0]], dtype=torch.float64)],
                               target="bilinear")
    entropy = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    assert loss.item() == pytest.approx(entropy / 4, rel=1e-4)
    with pytest.raises(ValueError, match="detection target"):
        unfold_softmax_loss(logits, [torch.zeros(1, 2)], target="gaussian")


def test_similarity_distillation_is_zero_on_the_reference_and_pulls_a_student_towards_it():
    generator = torch.Generator().manual_seed(0)
    # a 64-D reference and a 128-D student: only the similarity matrices are compared
    ref_a = F.normalize(torch.randn(50, 64, generator=generator), dim=1)
    ref_b = F.normalize(ref_a + 0.3 * torch.randn(50, 64, generator=generator), dim=1)
    visible = torch.ones(50, dtype=torch.bool)
    visible[45:] = False
    padded = lambda d: F.pad(d, (0, 64))  # noqa: E731  (same similarities, 128-D)
    same = similarity_distillation_loss(padded(ref_a), padded(ref_b), ref_a, ref_b, visible)
    assert same.item() == pytest.approx(0.0, abs=1e-5)
    student_a = torch.randn(50, 128, generator=generator, requires_grad=True)
    student_b = torch.randn(50, 128, generator=generator, requires_grad=True)
    optimizer = torch.optim.Adam([student_a, student_b], lr=0.05)
    losses = []
    for _ in range(150):
        loss = similarity_distillation_loss(F.normalize(student_a, dim=1),
                                            F.normalize(student_b, dim=1),
                                            ref_a, ref_b, visible)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.1 * losses[0]
    # the student learnt the reference's similarities, which a plain dual-softmax fit of the
    # diagonal alone does not pin down
    with torch.no_grad():
        student = F.normalize(student_a, dim=1)[:45] @ F.normalize(student_b, dim=1)[:45].t()
        reference = ref_a[:45] @ ref_b[:45].t()
    assert torch.corrcoef(torch.stack([student.flatten(), reference.flatten()]))[0, 1] > 0.8
    # invisible points play no part
    moved = student_b.detach().clone()
    moved[45:] = torch.randn(5, 128, generator=generator)
    assert similarity_distillation_loss(F.normalize(student_a, dim=1), F.normalize(moved, dim=1),
                                        ref_a, ref_b, visible).item() == pytest.approx(
        losses[-1], rel=0.05)


def _blob_cache(path, size: int = 64, crops_count: int = 4, seed: int = 0):
    """A small synthetic teacher cache: blob crops with keypoints at the blobs."""
    rng = np.random.default_rng(seed)
    crops, counts, keypoints, descriptors = [], [], [], []
    for _ in range(crops_count):
        crop = np.zeros((size, size, 3), np.uint8)
        points = rng.uniform(8, size - 8, (40, 2)).astype(np.float32)
        for x, y in points.astype(int):
            crop[y - 2:y + 3, x - 2:x + 3] = rng.integers(80, 255, 3)
        crops.append(crop)
        counts.append(len(points))
        keypoints.append(points)
        descriptors.append(F.normalize(torch.randn(40, 128), dim=1).numpy().astype(np.float16))
    np.savez(path, crops=np.stack(crops), counts=np.array(counts),
             keypoints=np.concatenate(keypoints), descriptors=np.concatenate(descriptors),
             crop_size=size, seed=0, provenance=json.dumps({"images_sha256": "ab" * 32}))
    return path


def test_a_pack_trains_like_its_cache_in_legs_that_resume(tmp_path):
    from clidd_ros.tools import train_cli
    from clidd_ros.training.teacher import TeacherCache, cache_provenance
    from clidd_ros.training.trainer import TrainConfig, train

    cache = _blob_cache(tmp_path / "cache.npz")
    pack = tmp_path / "pack.npz"
    assert train_cli.main(["pack", "--cache", str(cache), "--out", str(pack)]) == 0
    full, packed = TeacherCache(cache), TeacherCache(pack)
    assert len(packed) == len(full) and not packed.has_descriptors and full.has_descriptors
    # JPEG at quality 90: saturated colour blobs are its worst case (photographs: ~2)
    assert np.abs(packed.crops.astype(int) - full.crops.astype(int)).mean() < 6.0
    np.testing.assert_allclose(packed.keypoints, full.keypoints, atol=0.05)  # float16
    recorded = cache_provenance(pack)
    assert recorded["images_sha256"] == "ab" * 32
    assert recorded["packed_from"][0]["sha256"] == cache_provenance(cache)["sha256"]
    # the OP loss needs teacher descriptors, which the pack left out
    with pytest.raises(ValueError, match="holds no teacher descriptors"):
        train(TrainConfig(variant="A48", cache=str(pack), out=str(tmp_path / "op"),
                          iterations=1, batch_size=2, threads=1))
    # a leg ends on time, exports, and a resumed leg goes on under the same schedule
    cfg = TrainConfig(variant="A48", cache=str(pack), out=str(tmp_path / "legs"),
                      iterations=6, batch_size=2, threads=1, weights_override=(0.05, 0, 1),
                      leg_minutes=1e-6)
    exported = train(cfg)
    first = np.genfromtxt(tmp_path / "legs" / "log.csv", delimiter=",", names=True, ndmin=1)
    assert len(first) == 1 and exported.is_file()
    cfg.leg_minutes = None
    train(cfg, resume=True)
    log = np.genfromtxt(tmp_path / "legs" / "log.csv", delimiter=",", names=True)
    assert len(log) == 6 and log["lr"][1] > log["lr"][0]  # still warming up: one schedule


@pytest.mark.slow
def test_the_gpu_training_script_runs_legs_that_resume(tmp_path):
    """scripts/gpu_train_128.sh, here on the CPU (DEVICE=cpu): each call is one leg from the
    shipped file (then from the checkpoint), with a weight average, outputs in $OUT."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from clidd_ros.tools import train_cli

    repo = Path(__file__).resolve().parents[1]
    pack = tmp_path / "pack.npz"
    assert train_cli.main(["pack", "--cache", str(_blob_cache(tmp_path / "c.npz")),
                           "--out", str(pack)]) == 0
    run, out = tmp_path / "runs" / "gpu_U128", tmp_path / "out"
    env = {**os.environ, "PYTHON": sys.executable, "DEVICE": "cpu", "PACK": str(pack),
           "RUN": str(run), "OUT": str(out), "BATCH": "2", "KEYPOINTS": "32",
           "THREADS": "1", "ITERATIONS": "5"}
    for leg in (1, 2):
        subprocess.run(["bash", "scripts/gpu_train_128.sh", "U128", "0.0001"], cwd=repo,
                       env=env, check=True, capture_output=True, timeout=600)
        log = np.genfromtxt(out / str(run).lstrip("/") / "log.csv", delimiter=",",
                            names=True, ndmin=1)
        assert len(log) == leg
        assert (out / str(run).lstrip("/") / "U128_last.pt").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["init"]["path"] == "clidd_ros/weights/U128.pt"
    assert summary["config"]["device"] == "cpu"
    assert summary["weights"]["decay"] == 0.999
    assert summary["config"]["homography"]["max_rotation_deg"] == 35


def test_the_weight_average_follows_its_definition():
    from clidd_ros.training.averaging import WeightAverage

    model = torch.nn.Sequential(torch.nn.Linear(1, 1, bias=False), torch.nn.BatchNorm1d(1))
    with torch.no_grad():
        model[0].weight.fill_(0.0)
    average = WeightAverage(model, decay=0.5)
    for _ in range(2):
        with torch.no_grad():
            model[0].weight.fill_(1.0)
        model[1].num_batches_tracked += 3
        average.update(model)
    assert average.state["0.weight"].item() == pytest.approx(0.75)  # 0 -> 0.5 -> 0.75
    assert average.state["1.num_batches_tracked"].item() == 6  # counts follow the network
    with pytest.raises(ValueError, match="decay must be in"):
        WeightAverage(model, decay=1.0)
    with pytest.raises(ValueError, match="not of this network"):
        average.load_state_dict({"other": torch.zeros(1)})


def test_a_run_with_a_weight_average_exports_it_and_resumes_it(tmp_path):
    from clidd_ros import Extractor
    from clidd_ros.training.trainer import TrainConfig, train

    cache = _blob_cache(tmp_path / "cache.npz")
    out = tmp_path / "run"
    cfg = TrainConfig(variant="A48", cache=str(cache), out=str(out), iterations=4,
                      batch_size=2, threads=1, warmup_iterations=0, average_decay=0.5)
    exported = train(cfg)
    averaged = torch.load(exported, weights_only=True)
    last = torch.load(out / "A48_last.pt", weights_only=True)
    saved = torch.load(out / "checkpoint.pt", weights_only=True)
    name = next(k for k, v in last.items() if v.is_floating_point() and v.numel() > 8)
    assert not torch.equal(averaged[name], last[name])  # the average lags the last step
    torch.testing.assert_close(averaged[name], saved["average"][name].half())
    torch.testing.assert_close(last[name], saved["model"][name].half())
    assert json.loads((out / "summary.json").read_text())["weights"] == {
        "averaged": "A48.pt", "decay": 0.5, "last_step": "A48_last.pt"}
    Extractor("A48", weights=exported, device="cpu")  # a weights file like any other
    # resumed, the average goes on from the checkpoint's, not from the last weights
    cfg.iterations = 5
    train(cfg, resume=True)
    after = torch.load(out / "checkpoint.pt", weights_only=True)
    expected = saved["average"][name].lerp(after["model"][name], 0.5)
    torch.testing.assert_close(after["average"][name], expected)


def test_losses_compare_files_pair_for_pair_on_training_and_held_out_crops(tmp_path, capsys):
    """`clidd-train losses`: the same pairs for every file (a file measured twice gives the
    same figures, a held-out cache that is the training cache gives no gap), a trained
    network below a random one on both, and a JSON row per file with its sha256."""
    from clidd_ros.model import build_model, get_config
    from clidd_ros.tools import train_cli
    from clidd_ros.training.trainer import TrainConfig, train

    cache = _blob_cache(tmp_path / "train.npz")
    held_out = _blob_cache(tmp_path / "held.npz", seed=1)  # other crops
    trained = train(TrainConfig(variant="A48", cache=str(cache), out=str(tmp_path / "run"),
                                iterations=40, batch_size=2, threads=1))
    random_file = tmp_path / "random.pt"
    torch.save(build_model(get_config("A48")).state_dict(), random_file)
    out = tmp_path / "losses.json"
    args = ["losses", "--variant", "A48", "--weights", str(trained), "--variant", "A48",
            "--weights", str(random_file), "--variant", "A48", "--weights", str(trained),
            "--cache", str(cache), "--held-out", str(held_out), "--pairs", "4",
            "--keypoints", "32", "--threads", "1", "--out", str(out)]
    assert train_cli.main(args) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["weights_sha256"] for r in rows] == [sha256_of(trained), sha256_of(random_file),
                                                   sha256_of(trained)]
    assert rows[0]["training"] == rows[2]["training"] and rows[0]["held_out"] == rows[2]["held_out"]
    for split in ("training", "held_out"):
        assert rows[0][split]["us_mean"] < rows[1][split]["us_mean"]
    assert f"A48 {trained}: DS training " in capsys.readouterr().out
    same = tmp_path / "same.json"
    assert train_cli.main([*args[:args.index("--held-out") + 1], str(cache), "--pairs", "4",
                           "--keypoints", "32", "--threads", "1", "--out", str(same)]) == 0
    row = json.loads(same.read_text())["rows"][0]
    assert row["training"] == row["held_out"]
    with pytest.raises(SystemExit) as refused:
        train_cli.main(["losses", "--variant", "A48", "--variant", "A48", "--weights",
                        str(trained), "--cache", str(cache), "--held-out", str(held_out)])
    assert refused.value.code == 2
    assert "give one --weights per --variant (2), got 1" in capsys.readouterr().err
