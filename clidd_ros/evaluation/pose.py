"""Relative-pose accuracy on real multi-view scenes (the MegaDepth-1500 / ScanNet-1500 protocol).

A scene folder holds ``images/``, ``cameras.txt`` (per image: name, K (9, row-major), R (9),
t (3), world -> camera, x ~ K (R X + t), integer pixel coordinates at pixel centres, no lens
distortion) and ``pairs.txt`` (``nameA nameB`` per line). For each pair: detect in both images,
match, estimate the essential matrix with cv2.USAC_MAGSAC on normalised coordinates (threshold
``threshold_px`` / mean focal length), recover the pose, and take the pose error as the larger
of the rotation error and the angle between the translation directions (the direction's sign
ambiguity is ignored, as in the published protocol). A failed estimate counts as 180 degrees.
AUC@t is the area under the recall curve of that error up to t degrees, divided by t
(:func:`pose_auc`).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..training.data import load_rgb
from .methods import Method

AUC_THRESHOLDS = (5, 10, 20)
FAILED_DEG = 180.0
LEAVE_ONE_OUT = "AUC@10_leave_one_scene_out"  # the results' field of leave_one_scene_out


@dataclass(frozen=True)
class Camera:
    K: np.ndarray  # (3, 3) intrinsics
    R: np.ndarray  # (3, 3) world -> camera rotation
    t: np.ndarray  # (3,) world -> camera translation


@dataclass
class PoseScene:
    name: str
    image_dir: Path
    cameras: dict[str, Camera]
    pairs: list[tuple[str, str]] = field(default_factory=list)


def read_cameras(path: Path) -> dict[str, Camera]:
    cameras = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 22:
            raise ValueError(f"{path}:{number}: expected a name and 21 numbers "
                             f"(K 9, R 9, t 3), got {len(fields)} fields")
        values = np.array(fields[1:], np.float64)
        cameras[fields[0]] = Camera(values[:9].reshape(3, 3), values[9:18].reshape(3, 3),
                                    values[18:21])
    return cameras


def load_scene(folder: str | Path) -> PoseScene:
    folder = Path(folder)
    for needed in ("images", "cameras.txt", "pairs.txt"):
        if not (folder / needed).exists():
            raise FileNotFoundError(f"{folder} is not a pose scene: {needed} is missing")
    cameras = read_cameras(folder / "cameras.txt")
    pairs = []
    for number, line in enumerate((folder / "pairs.txt").read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 2 or fields[0] not in cameras or fields[1] not in cameras:
            raise ValueError(f"{folder / 'pairs.txt'}:{number}: {line!r} does not name two "
                             "images of cameras.txt")
        pairs.append((fields[0], fields[1]))
    return PoseScene(folder.name, folder / "images", cameras, pairs)


def load_scenes(root: str | Path) -> list[PoseScene]:
    """Every scene folder under ``root`` (or ``root`` itself when it is one), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"pose root not found: {root}")
    if (root / "pairs.txt").is_file():
        return [load_scene(root)]
    scenes = [load_scene(d) for d in sorted(root.iterdir()) if (d / "pairs.txt").is_file()]
    if not scenes:
        raise FileNotFoundError(f"no scene folders (with pairs.txt) under {root}")
    return scenes


def relative_pose(a: Camera, b: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(R_AB, t_AB) taking camera A's coordinates to camera B's."""
    rotation = b.R @ a.R.T
    return rotation, b.t - rotation @ a.t


def angle_between(u: np.ndarray, v: np.ndarray) -> float:
    cosine = float(u @ v) / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def pose_error(r_est: np.ndarray, t_est: np.ndarray, r_true: np.ndarray, t_true: np.ndarray
               ) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees."""
    cosine = (np.trace(r_est.T @ r_true) - 1.0) / 2.0
    rotation = float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
    direction = angle_between(t_est.ravel(), t_true.ravel())
    return rotation, min(direction, 180.0 - direction)


def estimate_relative_pose(points0: np.ndarray, points1: np.ndarray, K0: np.ndarray,
                           K1: np.ndarray, threshold_px: float = 1.0, seed: int = 0):
    """(R, t, inliers) from matched pixel points, or None when no pose can be found."""
    if len(points0) < 5:
        return None
    norm0 = cv2.undistortPoints(points0.reshape(-1, 1, 2).astype(np.float64), K0, None)
    norm1 = cv2.undistortPoints(points1.reshape(-1, 1, 2).astype(np.float64), K1, None)
    focal = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    cv2.setRNGSeed(seed)
    essential, mask = cv2.findEssentialMat(norm0, norm1, np.eye(3), method=cv2.USAC_MAGSAC,
                                           prob=0.99999, threshold=threshold_px / focal)
    if essential is None or mask is None:
        return None
    best = None
    for candidate in np.split(essential, len(essential) // 3):
        count, rotation, translation, _ = cv2.recoverPose(candidate, norm0, norm1, np.eye(3),
                                                          mask=mask.copy())
        if best is None or count > best[2]:
            best = (rotation, translation.ravel(), int(count))
    return best


def pose_auc(errors: np.ndarray, thresholds=AUC_THRESHOLDS) -> dict[str, float]:
    """Area under the recall-vs-error curve up to each threshold, in percent; the curve runs
    through (0, 0) and (sorted error k, k / n), linear between them (SuperGlue's pose_auc)."""
    errors = np.sort(np.asarray(errors, np.float64))
    recall = np.arange(1, len(errors) + 1) / max(len(errors), 1)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    result = {}
    for threshold in thresholds:
        last = np.searchsorted(errors, threshold)
        x = np.concatenate([errors[:last], [threshold]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        result[f"AUC@{threshold}"] = float(np.trapezoid(y, x) / threshold * 100)
    return result


@dataclass
class PoseResult:
    scene: str
    pair: tuple[str, str]
    error_deg: float  # max(rotation, direction); FAILED_DEG when no pose was found
    matches: int
    inliers: int


def evaluate_scenes(method: Method, scenes: list[PoseScene], threshold_px: float = 1.0,
                    on_pair: Callable[[], object] | None = None
                    ) -> tuple[list[PoseResult], float]:
    """Per-pair results of ``method`` and its mean detection time per image (seconds).

    Each image is detected once, however many pairs it is in; ``on_pair`` is called after each
    pair (a progress bar)."""
    by_matcher, seconds = evaluate_matchers(method.detect, {method.matcher: method.match},
                                            scenes, threshold_px, on_pair)
    return by_matcher[method.matcher], seconds


Matcher = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def evaluate_matchers(detect: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                      matchers: dict[str, Matcher], scenes: list[PoseScene],
                      threshold_px: float = 1.0, on_pair: Callable[[], object] | None = None
                      ) -> tuple[dict[str, list[PoseResult]], float]:
    """{matcher name: per-pair results} of one detector matched by each of ``matchers``
    (descriptors -> idx0, idx1), and the mean detection time per image (seconds). Each image is
    detected once for all of them; ``on_pair`` is called after each pair."""
    results: dict[str, list[PoseResult]] = {name: [] for name in matchers}
    detect_times = []
    for scene in scenes:
        features = {}

        def detected(name, scene=scene, features=features):
            if name not in features:
                image = load_rgb(scene.image_dir / name)
                start = time.perf_counter()
                features[name] = detect(image)
                detect_times.append(time.perf_counter() - start)
            return features[name]

        for name0, name1 in scene.pairs:
            (kps0, desc0), (kps1, desc1) = detected(name0), detected(name1)
            cam0, cam1 = scene.cameras[name0], scene.cameras[name1]
            for matcher_name, matcher in matchers.items():
                idx0, idx1 = matcher(desc0, desc1)
                results[matcher_name].append(_pair_result(
                    scene.name, (name0, name1), kps0[idx0], kps1[idx1], cam0, cam1,
                    threshold_px))
            if on_pair is not None:
                on_pair()
    return results, float(np.mean(detect_times)) if detect_times else 0.0


def _pair_result(scene: str, pair: tuple[str, str], points0: np.ndarray, points1: np.ndarray,
                 cam0: Camera, cam1: Camera, threshold_px: float) -> PoseResult:
    estimate = estimate_relative_pose(points0, points1, cam0.K, cam1.K, threshold_px)
    if estimate is None:
        return PoseResult(scene, pair, FAILED_DEG, len(points0), 0)
    r_true, t_true = relative_pose(cam0, cam1)
    error = max(pose_error(estimate[0], estimate[1], r_true, t_true))
    return PoseResult(scene, pair, error, len(points0), estimate[2])


def leave_one_scene_out(results: list[PoseResult], threshold: int = 10) -> dict[str, float]:
    """AUC@``threshold`` over the pairs of every scene but one, per scene left out. A gain
    that one scene makes on its own (a few pairs whose errors cross the threshold) shows as a
    loss with that scene left out."""
    scenes = dict.fromkeys(r.scene for r in results)
    return {left_out: pose_auc(np.array([r.error_deg for r in results if r.scene != left_out]),
                               (threshold,))[f"AUC@{threshold}"]
            for left_out in scenes if len(scenes) > 1}


def row_leave_one_scene_out(row: dict) -> dict[str, float]:
    """:func:`leave_one_scene_out` of a ``clidd-eval pose`` result row: its field, or computed
    from its ``pairs_detail`` (rows written before the field), {} when it has neither."""
    if row.get(LEAVE_ONE_OUT):
        return row[LEAVE_ONE_OUT]
    return leave_one_scene_out([PoseResult(p["scene"], tuple(p["pair"]), p["error_deg"],
                                           p["matches"], p["inliers"])
                                for p in row.get("pairs_detail", [])])


def summarise(results: list[PoseResult]) -> dict[str, dict[str, float]]:
    """AUCs, median error, matches and inliers over all pairs ("all") and per scene."""
    groups = {"all": results}
    for result in results:
        groups.setdefault(result.scene, []).append(result)
    summary = {}
    for name, group in groups.items():
        errors = np.array([r.error_deg for r in group])
        summary[name] = {**pose_auc(errors), "median_error_deg": float(np.median(errors)),
                         "matches": float(np.mean([r.matches for r in group])),
                         "inliers": float(np.mean([r.inliers for r in group])),
                         "pairs": len(group)}
    return summary
