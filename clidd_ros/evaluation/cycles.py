"""Rotation cycle consistency on real image sequences that have no ground truth.

For frames i < j < l of one sequence, the relative rotations estimated from each pair's
matches (essential matrix, the relative-pose protocol of :mod:`.pose`) must compose:
R_il = R_jl R_ij. The angle of R_il^T R_jl R_ij is the triplet's cycle error; it is zero for
exact estimates and grows with every pair's rotation error, so a method's cycle errors
measure how well its matches fix rotation where no poses are known. It is a check on scenes
that chose no shipped file (../shared/data/sequences: KITTI driving, TUM RGB-D indoor), not a
replacement for the relative-pose AUC on calibrated scenes: errors that repeat in all three
pairs cancel, and translation is not measured.

Triplets span at most ``max_span`` frames; a pair without a pose gives its triplets the
error FAILED_DEG. The interval of the median resamples the triplets' first frames (all
triplets that start at one frame go together, since they share pairs); two methods are
compared on the same triplets by the paired change of their medians.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..vo import CameraModel, rotation_angle_deg
from .pose import estimate_relative_pose

MAX_SPAN = 12
FAILED_DEG = 180.0
THRESHOLDS_DEG = (0.5, 1.0)


def triplets(frames: int, max_span: int = MAX_SPAN) -> list[tuple[int, int, int]]:
    """Every (i, j, l) with i < j < l < ``frames`` and l - i <= ``max_span``."""
    return [(i, j, last) for i in range(frames)
            for last in range(i + 2, min(frames, i + max_span + 1))
            for j in range(i + 1, last)]


def cycle_error_deg(r_ij: np.ndarray, r_jl: np.ndarray, r_il: np.ndarray) -> float:
    """Angle of R_il^T R_jl R_ij (rotations map points of the first frame into the second)."""
    return rotation_angle_deg(r_il.T @ r_jl @ r_ij)


def undistorted_pixels(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    """(N, 2) pixel points with lens distortion removed, in the same camera matrix."""
    if camera.distortion.size == 0:
        return np.asarray(points, np.float64)
    normalised = camera.normalise(points)
    homogeneous = np.concatenate([normalised, np.ones((len(normalised), 1))], axis=1)
    return (homogeneous @ camera.K.T)[:, :2]


@dataclass
class SequenceCycles:
    """One method's cycle errors on one sequence, in the order of ``triplets``, and the
    estimated rotation of each pair (None where no pose was found)."""

    sequence: str
    triplets: list[tuple[int, int, int]]
    errors_deg: np.ndarray
    rotations: dict[tuple[int, int], np.ndarray | None]

    @property
    def pairs(self) -> int:
        return len(self.rotations)

    @property
    def failed_pairs(self) -> int:
        return sum(rotation is None for rotation in self.rotations.values())


def sequence_cycles(detect: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                    match: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
                    name: str, images: list[np.ndarray], camera: CameraModel,
                    max_span: int = MAX_SPAN,
                    threshold_px: float = 1.0) -> SequenceCycles:
    """Detect on every image, estimate the rotation of every pair a triplet needs, and
    return the triplets' cycle errors."""
    if len(images) < 3:
        raise ValueError(f"{name}: {len(images)} frames; a rotation cycle needs at least 3")
    features = []
    for image in images:
        points, descriptors = detect(image)
        features.append((undistorted_pixels(points, camera), descriptors))
    chosen = triplets(len(images), max_span)
    needed = sorted({pair for i, j, last in chosen for pair in ((i, j), (j, last), (i, last))})
    rotations = {}
    for a, b in needed:
        (points0, descriptors0), (points1, descriptors1) = features[a], features[b]
        idx0, idx1 = match(descriptors0, descriptors1)
        pose = estimate_relative_pose(points0[idx0], points1[idx1], camera.K, camera.K,
                                      threshold_px)
        rotations[a, b] = None if pose is None else pose[0]
    errors = []
    for i, j, last in chosen:
        parts = rotations[i, j], rotations[j, last], rotations[i, last]
        errors.append(FAILED_DEG if any(r is None for r in parts) else cycle_error_deg(*parts))
    return SequenceCycles(name, chosen, np.asarray(errors, np.float64), rotations)


def _bootstrap(statistic: Callable[[np.ndarray], float], first_frames: np.ndarray,
               draws: int, seed: int, level: float) -> tuple[float, float]:
    """Interval of ``statistic(indices)`` over draws of whole first-frame groups."""
    groups = [np.flatnonzero(first_frames == s) for s in np.unique(first_frames)]
    rng = np.random.default_rng(seed)
    values = np.empty(draws)
    for draw in range(draws):
        picked = rng.integers(0, len(groups), len(groups))
        values[draw] = statistic(np.concatenate([groups[k] for k in picked]))
    tail = (1.0 - level) / 2.0
    return float(np.quantile(values, tail)), float(np.quantile(values, 1.0 - tail))


def median_interval(cycles: SequenceCycles, draws: int = 2000, seed: int = 0,
                    level: float = 0.9) -> tuple[float, float]:
    """Bootstrap interval of the median cycle error, resampling first frames."""
    errors = cycles.errors_deg
    return _bootstrap(lambda picked: float(np.median(errors[picked])),
                      np.array([i for i, _, _ in cycles.triplets]), draws, seed, level)


def paired_median_change(before: np.ndarray, after: np.ndarray, frames: int,
                         max_span: int = MAX_SPAN, draws: int = 2000, seed: int = 0,
                         level: float = 0.9) -> tuple[float, float, float]:
    """median(after) - median(before) of two methods' errors on the same triplets, with its
    bootstrap interval (both scored on the same drawn first frames)."""
    chosen = triplets(frames, max_span)
    before, after = np.asarray(before, np.float64), np.asarray(after, np.float64)
    if not len(before) == len(after) == len(chosen):
        raise ValueError(f"cycle errors of {len(before)} and {len(after)} triplets, but "
                         f"{frames} frames spanning <= {max_span} make {len(chosen)}")

    def change(picked):
        return float(np.median(after[picked]) - np.median(before[picked]))

    low, high = _bootstrap(change, np.array([i for i, _, _ in chosen]), draws, seed, level)
    return change(np.arange(len(chosen))), low, high


def summarise(cycles: SequenceCycles) -> dict:
    """Median (with its 90 % interval), 90th percentile and the share of triplets within
    each of THRESHOLDS_DEG of a sequence's cycle errors."""
    errors = cycles.errors_deg
    low, high = median_interval(cycles)
    frames = max(last for _, _, last in cycles.triplets) + 1 if cycles.triplets else 0
    summary = {"frames": frames, "triplets": len(errors), "pairs": cycles.pairs,
               "failed_pairs": cycles.failed_pairs,
               "median_deg": float(np.median(errors)), "median_interval_deg": [low, high],
               "p90_deg": float(np.percentile(errors, 90))}
    for threshold in THRESHOLDS_DEG:
        summary[f"within_{threshold:g}_deg"] = float(100.0 * np.mean(errors <= threshold))
    summary["errors_deg"] = [round(float(e), 5) for e in errors]  # for paired comparisons
    return summary


def row_changes(before: dict, after: dict, draws: int = 2000,
                seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """Per sequence measured in both ``clidd-eval cycles`` rows: the paired change of the
    median cycle error from ``before`` to ``after`` and its 90 % interval (degrees)."""
    if before.get("max_span") != after.get("max_span"):
        raise ValueError(f"rows of different triplet spans ({before.get('max_span')} and "
                         f"{after.get('max_span')}): measure both in one call")
    changes = {}
    for name, first in before["sequences"].items():
        second = after["sequences"].get(name)
        if second is None:
            continue
        if "errors_deg" not in first or "errors_deg" not in second:
            raise ValueError(f"{name}: rows without per-triplet errors (older results)")
        changes[name] = paired_median_change(first["errors_deg"], second["errors_deg"],
                                             first["frames"], before["max_span"], draws, seed)
    if not changes:
        raise ValueError("the two rows share no sequence")
    return changes
