"""Distillation training loop: resumable, CSV log, tqdm bar, loss-curve PNG, exported weights."""
from __future__ import annotations

import csv
import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from ..extractor import resolve_device
from ..model import build_model, get_config
from ..model.weights import load_into, read_state_dict, sha256_of, shipped_path
from .averaging import WeightAverage
from .data import HomographyRanges, make_pair, photometric
from .losses import (
    dual_softmax_loss,
    orthogonal_procrustes_loss,
    similarity_distillation_loss,
    unfold_softmax_loss,
)
from .teacher import ParallaxCache, TeacherCache, cache_provenance, check_cache

# Loss weights (w_DS, w_OP, w_US) of the paper's Table "Loss weighting configurations".
LOSS_WEIGHTS = {
    "A48": (0.05, 1.0, 1.0), "N64": (0.1, 1.0, 1.0), "T64": (0.5, 1.0, 1.0),
    "S64": (1.0, 0.0, 1.0), "M64": (1.0, 0.0, 1.0), "L64": (1.0, 0.0, 1.0),
    "G128": (1.0, 0.0, 1.0), "E128": (1.0, 0.0, 1.0), "U128": (1.0, 0.0, 1.0),
}
LOG_FIELDS = ["iteration", "elapsed_s", "lr", "loss", "ds", "op", "us", "kd"]


@dataclass
class TrainConfig:
    variant: str
    cache: str  # one .npz or several joined with commas
    out: str
    images: str | None = None  # the photographs the cache must have been built from
    iterations: int = 3000
    minutes: float | None = None  # wall-clock budget; progress = max(iterations, time) fraction
    batch_size: int = 4
    max_keypoints: int = 1024  # teacher keypoints per crop (the paper: 1024)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    schedule: str = "cosine"  # "cosine" (to 1 % of lr) or "step" (the paper: lr halved per epoch)
    epochs: int = 3  # "step": the paper's 3 epochs, lr halved after each
    warmup_iterations: int = 100  # linear warm-up at the start of each schedule segment
    restart_lr_factor: float = 0.25  # peak of a segment begun by extending a resumed run
    seed: int = 0
    checkpoint_every: int = 200
    threads: int = 2
    homography: HomographyRanges = field(default_factory=HomographyRanges)
    weights_override: tuple[float, float, float] | None = None  # (w_DS, w_OP, w_US)
    parallax_cache: str | None = None  # rendered 3D pairs (teacher.build_parallax_cache)
    parallax_fraction: float = 0.5  # of the samples, when parallax_cache is given
    detection_target: str = "nearest"  # losses.DETECTION_TARGETS: rounded or bilinear keypoints
    device: str = "cpu"  # "cpu", "cuda[:N]" or "auto"; batches are built on the CPU either way
    # stop this leg after so many minutes (checkpoint and export as at the end) without
    # touching the schedule: a long run in slices that fit a machine's per-command limit
    leg_minutes: float | None = None
    # a trained CLIDD network whose similarity matrices the student also learns
    # (losses.similarity_distillation_loss): "VARIANT" (its shipped file) or "VARIANT=PATH"
    distil_from: str | None = None
    distil_weight: float = 1.0
    # > 0: also keep an exponential moving average of the weights (averaging.WeightAverage),
    # exported as OUT/VARIANT.pt; the last step's weights go to OUT/VARIANT_last.pt
    average_decay: float = 0.0

    @property
    def loss_weights(self) -> tuple[float, float, float]:
        """The paper's (w_DS, w_OP, w_US) for the variant unless overridden."""
        return tuple(self.weights_override or LOSS_WEIGHTS[self.variant])


def _pad(points: list[np.ndarray], device: torch.device
         ) -> tuple[torch.Tensor, torch.Tensor]:
    n_max = max(len(p) for p in points)
    padded = torch.zeros(len(points), n_max, 2)
    valid = torch.zeros(len(points), n_max, dtype=torch.bool)
    for b, p in enumerate(points):
        padded[b, :len(p)] = torch.from_numpy(p)
        valid[b, :len(p)] = True
    return padded.to(device), valid.to(device)


class TrainSample(NamedTuple):
    image_a: np.ndarray  # (S, S, 3) uint8
    image_b: np.ndarray  # warp of A, (S, S, 3) uint8
    detections: np.ndarray  # all teacher keypoints on A (detection target)
    keypoints_a: np.ndarray  # teacher keypoints used for description, (N, 2)
    teacher_descriptors: np.ndarray  # (N, 128)
    keypoints_b: np.ndarray  # keypoints_a warped into B, (N, 2)
    visible: np.ndarray  # (N,) bool, keypoints_b inside B


def _images(arrays: list[np.ndarray], device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.stack(arrays)).to(device).permute(0, 3, 1, 2).float() / 255.0


def training_step(model, batch: list[TrainSample], weights,
                  detection_target: str = "nearest", reference=None,
                  distil_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """The weighted DS + OP + US (+ KD with a ``reference`` network) loss of one batch, with
    its parts, on the model's device."""
    w_ds, w_op, w_us = weights
    device = next(model.parameters()).device
    images_a = _images([s.image_a for s in batch], device)
    images_b = _images([s.image_b for s in batch], device)
    size = tuple(images_a.shape[-2:])
    count = len(batch)
    levels = model.backbone(torch.cat([images_a, images_b]))
    logits = model.detect([level[:count] for level in levels])
    kps_a, valid = _pad([s.keypoints_a for s in batch], device)
    kps_b, _ = _pad([s.keypoints_b for s in batch], device)
    desc_a = model.describe([level[:count] for level in levels], kps_a, size, backend="torch")
    desc_b = model.describe([level[count:] for level in levels], kps_b, size, backend="torch")
    ds = torch.stack([
        dual_softmax_loss(desc_a[b][valid[b]], desc_b[b][valid[b]],
                          torch.from_numpy(batch[b].visible).to(device))
        for b in range(count)
    ]).mean()
    op = torch.zeros((), device=device)
    if w_op > 0:
        teacher = torch.from_numpy(np.concatenate([s.teacher_descriptors for s in batch]))
        teacher = teacher.to(device)
        op = orthogonal_procrustes_loss(desc_a[valid], teacher)
    us = unfold_softmax_loss(logits, [torch.from_numpy(s.detections) for s in batch],
                             target=detection_target)
    kd = torch.zeros((), device=device)
    if reference is not None:
        with torch.no_grad():
            ref_levels = reference.backbone(torch.cat([images_a, images_b]))
            ref_a = reference.describe([level[:count] for level in ref_levels], kps_a, size,
                                       backend="torch")
            ref_b = reference.describe([level[count:] for level in ref_levels], kps_b, size,
                                       backend="torch")
        kd = torch.stack([
            similarity_distillation_loss(desc_a[b][valid[b]], desc_b[b][valid[b]],
                                         ref_a[b][valid[b]], ref_b[b][valid[b]],
                                         torch.from_numpy(batch[b].visible).to(device))
            for b in range(count)
        ]).mean()
    total = w_ds * ds + w_op * op + w_us * us + distil_weight * kd
    return {"loss": total, "ds": ds, "op": op, "us": us, "kd": kd}


def load_reference(spec: str, device: torch.device) -> tuple[torch.nn.Module, dict]:
    """The frozen network named by ``TrainConfig.distil_from`` and a record of its file."""
    variant, _, path = spec.partition("=")
    path = Path(path) if path else shipped_path(variant)
    reference = build_model(get_config(variant))
    load_into(reference, read_state_dict(path), str(path))
    reference = reference.to(device).eval().requires_grad_(False)
    return reference, {"variant": variant, "path": str(path), "sha256": sha256_of(path)}


def _subset(count: int, cfg: TrainConfig, rng: np.random.Generator) -> slice | np.ndarray:
    """The teacher keypoints used for description: all, or ``max_keypoints`` at random."""
    if count > cfg.max_keypoints:
        return rng.choice(count, cfg.max_keypoints, replace=False)
    return slice(None)


def _sample_batch(cache: TeacherCache, cfg: TrainConfig, rng: np.random.Generator,
                  parallax: ParallaxCache | None = None):
    """A batch of homography pairs of cached crops, each replaced by a rendered 3D pair
    with probability ``cfg.parallax_fraction`` when ``parallax`` is given."""
    batch = []
    for index in rng.integers(0, len(cache), cfg.batch_size):
        if parallax is not None and rng.random() < cfg.parallax_fraction:
            image_a, image_b, detections, descriptors, kps_b, visible = \
                parallax[int(rng.integers(len(parallax)))]
            keep = _subset(len(detections), cfg, rng)
            batch.append(TrainSample(photometric(image_a, rng), photometric(image_b, rng),
                                     detections, detections[keep], descriptors[keep],
                                     kps_b[keep], visible[keep]))
            continue
        crop, detections, descriptors = cache[int(index)]
        keep = _subset(len(detections), cfg, rng)
        keypoints, descriptors = detections[keep], descriptors[keep]
        image_a, image_b, kps_b, visible, _ = make_pair(crop, keypoints, cfg.homography, rng)
        batch.append(TrainSample(image_a, image_b, detections, keypoints, descriptors, kps_b,
                                 visible))
    return batch


SCHEDULES = ("cosine", "step")


@dataclass
class LrSegment:
    """One stretch of the lr schedule: from ``start_progress`` (fraction of the run's budget)
    to the end of the budget, peaking at ``peak_lr``. A new run is one segment; resuming with a
    larger budget begins a second one where the first stopped, so the lr never jumps back to
    the initial value (which cost the longer A48 and S64 runs what they had learnt)."""

    start_progress: float = 0.0
    start_iteration: int = 0
    peak_lr: float = 0.0


def lr_at(cfg: TrainConfig, segment: LrSegment, progress: float, iteration: int) -> float:
    local = (progress - segment.start_progress) / max(1.0 - segment.start_progress, 1e-9)
    local = min(max(local, 0.0), 1.0)
    if cfg.schedule == "step":
        lr = segment.peak_lr * 0.5 ** min(int(local * cfg.epochs), cfg.epochs - 1)
    else:
        floor = 0.01 * segment.peak_lr
        lr = floor + (segment.peak_lr - floor) * 0.5 * (1.0 + np.cos(np.pi * local))
    warm = iteration - segment.start_iteration
    if warm < cfg.warmup_iterations:
        lr *= (warm + 1) / cfg.warmup_iterations
    return float(lr)


def _progress(cfg: TrainConfig, iteration: int, elapsed: float) -> float:
    progress = iteration / cfg.iterations
    if cfg.minutes:
        progress = max(progress, elapsed / (60 * cfg.minutes))
    return progress


def resumed_segment(cfg: TrainConfig, state: dict) -> LrSegment:
    """The schedule segment a resumed run continues: the saved one when the budget is the one
    it was saved under, else a new segment from here at ``restart_lr_factor`` * lr."""
    iteration, elapsed = int(state["iteration"]), float(state["elapsed_s"])
    progress = _progress(cfg, iteration, elapsed)
    saved = state.get("lr_segment")
    if saved is not None and progress >= float(state.get("progress", 1.0)) - 1e-6:
        return LrSegment(**saved)
    return LrSegment(progress, iteration, cfg.lr * cfg.restart_lr_factor)


def train(cfg: TrainConfig, resume: bool = False, init: Path | None = None) -> Path:
    """Train ``cfg.variant``; returns the path of the exported weights (``OUT/VARIANT.pt``).

    ``init``: weights to start a new run from (the optimizer and lr schedule start afresh).
    """
    if cfg.schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {cfg.schedule!r}")
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint_path = out / "checkpoint.pt"
    log_path = out / "log.csv"
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    model = build_model(get_config(cfg.variant)).to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    cache_files = cfg.cache.split(",")
    data = [check_cache(f, cfg.images) if cfg.images else cache_provenance(f)
            for f in cache_files]
    cache = TeacherCache(cache_files)
    if cfg.loss_weights[1] > 0 and not cache.has_descriptors:
        raise ValueError(f"{cfg.cache} holds no teacher descriptors, which the OP loss "
                         f"(w_OP = {cfg.loss_weights[1]}) needs: --loss-weights DS,0,US, or "
                         "a pack made with descriptors")
    parallax = None
    if cfg.parallax_cache:
        if not 0.0 < cfg.parallax_fraction <= 1.0:
            raise ValueError(f"parallax_fraction must be in (0, 1], got {cfg.parallax_fraction}")
        parallax_files = cfg.parallax_cache.split(",")
        data += [check_cache(f, cfg.images) if cfg.images else cache_provenance(f)
                 for f in parallax_files]
        parallax = ParallaxCache(parallax_files)
        if parallax.crop_size != cache.crop_size:
            raise ValueError(f"the parallax cache's pairs are {parallax.crop_size} px, the "
                             f"crops {cache.crop_size} px: a batch needs one size")
    reference, distilled_from = None, None
    if cfg.distil_from:
        reference, distilled_from = load_reference(cfg.distil_from, device)
        data.append({"distilled_from": distilled_from})
    start_iter, elapsed_before = 0, 0.0
    segment = LrSegment(peak_lr=cfg.lr)
    saved_average = None
    if resume and checkpoint_path.is_file():
        state = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start_iter, elapsed_before = int(state["iteration"]), float(state["elapsed_s"])
        segment = resumed_segment(cfg, state)
        saved_average = state.get("average")
    else:
        if init is not None:
            load_into(model, read_state_dict(init), str(init))
            # kept beside the checkpoint, so a resumed run still says where it began
            (out / "init.json").write_text(json.dumps(
                {"path": str(init), "sha256": sha256_of(Path(init))}, indent=2))
        elif (out / "init.json").exists():
            (out / "init.json").unlink()
        if log_path.exists():
            log_path.unlink()
    average = None
    if cfg.average_decay > 0:  # from the weights this run (or leg) begins with
        average = WeightAverage(model, cfg.average_decay)
        if saved_average is not None:
            average.load_state_dict(saved_average)
    rng = np.random.default_rng(cfg.seed + start_iter)
    (out / "config.json").write_text(json.dumps({**asdict(cfg), "data": data}, indent=2))
    new_log = not log_path.exists()
    fields = LOG_FIELDS if new_log else _log_header(log_path)
    started = time.time() - elapsed_before
    leg_ends = time.time() + 60 * cfg.leg_minutes if cfg.leg_minutes else float("inf")
    iteration = start_iter
    last = {}
    with open(log_path, "a", newline="") as log_file, \
            tqdm(total=cfg.iterations, initial=start_iter, desc=f"train {cfg.variant}") as bar:
        writer = csv.DictWriter(log_file, fields, extrasaction="ignore")
        if new_log:
            writer.writeheader()
        while True:
            elapsed = time.time() - started
            progress = _progress(cfg, iteration, elapsed)
            if progress >= 1.0 or (iteration > start_iter and time.time() >= leg_ends):
                break  # a leg makes at least one step
            lr = lr_at(cfg, segment, progress, iteration)
            for group in optimizer.param_groups:
                group["lr"] = lr
            losses = training_step(model, _sample_batch(cache, cfg, rng, parallax),
                                   cfg.loss_weights, cfg.detection_target, reference,
                                   cfg.distil_weight)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            if average is not None:
                average.update(model)
            iteration += 1
            last = {k: float(v.detach()) for k, v in losses.items()}
            writer.writerow({"iteration": iteration, "elapsed_s": round(elapsed, 1), "lr": lr,
                             **{k: round(v, 5) for k, v in last.items()}})
            bar.update(1)
            bar.set_postfix(loss=f"{last['loss']:.3f}", ds=f"{last['ds']:.2f}",
                            us=f"{last['us']:.3f}", kd=f"{last['kd']:.3f}")
            if iteration % cfg.checkpoint_every == 0:
                log_file.flush()
                _save_checkpoint(checkpoint_path, model, optimizer, iteration,
                                 time.time() - started, cfg, segment, average)
    wall = time.time() - started
    _save_checkpoint(checkpoint_path, model, optimizer, iteration, wall, cfg, segment, average)
    exported = out / f"{cfg.variant}.pt"
    if average is None:
        _export(model.state_dict(), exported)
    else:
        _export(average.state, exported)
        _export(model.state_dict(), out / f"{cfg.variant}_last.pt")
    summary = {"variant": cfg.variant, "iterations": iteration, "wall_time_s": round(wall, 1),
               "machine": f"{platform.machine()} {platform.processor() or ''} "
                          f"{torch.get_num_threads()} threads".strip(),
               "device": torch.cuda.get_device_name(device) if device.type == "cuda"
               else "cpu",
               "final_losses": last, "config": asdict(cfg), "data": data}
    if average is not None:  # which file is which: the average is the run's weights
        summary["weights"] = {"averaged": exported.name, "decay": cfg.average_decay,
                              "last_step": f"{cfg.variant}_last.pt"}
    if (out / "init.json").is_file():
        summary["init"] = json.loads((out / "init.json").read_text())
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_losses(log_path, out / "loss_curve.png", cfg.variant)
    return exported


def _log_header(log_path: Path) -> list[str]:
    """The columns of an existing log (a run resumed from before a loss term existed)."""
    with open(log_path, newline="") as handle:
        return next(csv.reader(handle), LOG_FIELDS)


def _export(state: dict[str, torch.Tensor], path: Path) -> None:
    """A weights file as shipped: float tensors in half precision, on the CPU."""
    torch.save({k: (v.half() if v.is_floating_point() else v).cpu() for k, v in state.items()},
               path)


def _save_checkpoint(path: Path, model, optimizer, iteration: int, elapsed: float,
                     cfg: TrainConfig, segment: LrSegment,
                     average: WeightAverage | None = None) -> None:
    tmp = path.with_suffix(".tmp")
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "iteration": iteration, "elapsed_s": elapsed,
             "progress": _progress(cfg, iteration, elapsed), "lr_segment": asdict(segment)}
    if average is not None:
        state["average"] = average.state
    torch.save(state, tmp)
    tmp.replace(path)


def plot_losses(log_path: Path, png_path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_path) as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        return
    its = np.array([int(r["iteration"]) for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4))
    window = max(1, len(rows) // 50)
    kernel = np.ones(window) / window
    for key in ("loss", "ds", "op", "us", "kd"):
        if key not in rows[0]:
            continue
        values = np.array([float(r[key]) for r in rows])
        if np.allclose(values, 0):
            continue
        smooth = np.convolve(values, kernel, mode="valid")
        ax.plot(its[window - 1:], smooth, label=key)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (moving average)")
    ax.set_yscale("log")
    ax.set_title(f"CLIDD-{title} training")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def pair_losses(model, cache: TeacherCache, pairs: int, max_keypoints: int = 1024,
                seed: int = 0, homography: HomographyRanges | None = None
                ) -> dict[str, float]:
    """The DS and US losses (no gradient, inference mode) of ``model`` on ``pairs``
    homography pairs of ``cache``, one crop each, drawn by ``seed``: the same pairs for every
    network, so files compare pair for pair. On a cache of held-out photographs against one
    of the training photographs, the gap says how much a network learnt the photographs
    rather than the task."""
    cfg = TrainConfig(variant="", cache="", out="", batch_size=1, max_keypoints=max_keypoints,
                      homography=homography or HomographyRanges())
    rng = np.random.default_rng(seed)
    was_training = model.training
    model.eval()
    ds, us = [], []
    try:
        with torch.no_grad():
            for _ in range(pairs):
                parts = training_step(model, _sample_batch(cache, cfg, rng), (1.0, 0.0, 1.0))
                ds.append(float(parts["ds"]))
                us.append(float(parts["us"]))
    finally:
        model.train(was_training)
    return {"pairs": pairs, "ds_mean": float(np.mean(ds)), "ds_median": float(np.median(ds)),
            "us_mean": float(np.mean(us))}
