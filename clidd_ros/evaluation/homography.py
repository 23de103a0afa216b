"""Homography-estimation accuracy (the paper's HPatches protocol) on synthetic or real pairs.

For each pair: detect in both images, match, estimate H with cv2.USAC_MAGSAC, and take the
mean distance of the four image corners mapped by the estimated vs the true H. MHA@t is the
fraction of pairs with corner error <= t px. Matching precision@3 px is the fraction of matches
whose keypoint in image 0, mapped by the true H, lands within 3 px of its partner.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..training.data import IMAGE_SUFFIXES, list_images, load_rgb, photometric, warp_points
from .methods import Method

THRESHOLDS = (1, 3, 5)
EVAL_SIZE = (480, 640)  # (H, W)


@dataclass
class HomographyPair:
    name: str
    image0: np.ndarray
    image1: np.ndarray
    homography: np.ndarray  # maps image0 pixels to image1 pixels


def eval_homography(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Random viewpoint change: each corner moved by up to 15 % of the image size, plus a
    rotation of up to 20 degrees and a scale in [0.75, 1.25] about the centre."""
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]],
                       np.float32)
    centre = corners.mean(0)
    angle = np.deg2rad(rng.uniform(-20, 20))
    scale = rng.uniform(0.75, 1.25)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]) * scale
    moved = (corners - centre) @ rot.T + centre
    moved += rng.uniform(-0.15, 0.15, (4, 2)) * np.array([width, height])
    return cv2.getPerspectiveTransform(corners, moved.astype(np.float32))


def synthetic_pairs(folder: str | Path, seed: int = 0, size: tuple[int, int] = EVAL_SIZE
                    ) -> list[HomographyPair]:
    """One pair per image: image0 = the photo resized to ``size``, image1 = its warp with
    photometric changes; the same seed gives the same pairs."""
    rng = np.random.default_rng(seed)
    height, width = size
    pairs = []
    for path in list_images(folder):
        image = cv2.resize(load_rgb(path), (width, height), interpolation=cv2.INTER_AREA)
        homography = eval_homography(rng, height, width)
        warped = cv2.warpPerspective(image, homography, (width, height), flags=cv2.INTER_LINEAR)
        pairs.append(HomographyPair(path.stem, image, photometric(warped, rng), homography))
    return pairs


def _image_in(folder: Path, stem: str) -> Path | None:
    found = [p for p in sorted(folder.glob(f"{stem}.*")) if p.suffix.lower() in IMAGE_SUFFIXES]
    return found[0] if found else None


def _read_homography(path: Path) -> np.ndarray:
    try:
        homography = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise ValueError(f"{path}: not a 3x3 matrix of numbers ({exc})") from None
    if homography.shape != (3, 3) or not np.isfinite(homography).all():
        raise ValueError(f"{path}: expected a finite 3x3 matrix, got shape {homography.shape}")
    return homography / homography[2, 2]


def real_pairs(root: str | Path) -> list[HomographyPair]:
    """Real planar pairs under ``root``, one folder each, in either layout:

    * ``1.*``, ``2.*`` and ``H.txt`` (x2 ~ H x1), as ../shared/data/realval/homography;
    * HPatches sequences: ``1.ppm`` .. ``6.ppm`` and ``H_1_k`` -> pairs (1, k).

    ``root`` may itself be one such folder. Images are kept at their stored size."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"homography root not found: {root}")
    folders = [root] if _image_in(root, "1") else sorted(d for d in root.iterdir() if d.is_dir())
    pairs = []
    for folder in folders:
        first = _image_in(folder, "1")
        if first is None:
            continue
        targets = [(folder / "H.txt", _image_in(folder, "2"), folder.name)]
        if not targets[0][0].is_file():
            targets = [(h, _image_in(folder, h.name.split("_")[-1]), f"{folder.name}/1-"
                        f"{h.name.split('_')[-1]}") for h in sorted(folder.glob("H_1_*"))]
        image0 = None
        for h_path, second, name in targets:
            if second is None or not h_path.is_file():
                continue
            image0 = load_rgb(first) if image0 is None else image0
            pairs.append(HomographyPair(name, image0, load_rgb(second), _read_homography(h_path)))
    if not pairs:
        raise FileNotFoundError(f"no homography pairs (1.*, 2.*, H.txt or HPatches H_1_k) "
                                f"under {root}")
    return pairs


def corner_error(estimated: np.ndarray | None, truth: np.ndarray, height: int, width: int
                 ) -> float:
    if estimated is None:
        return float("inf")
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]],
                       np.float64)
    return float(np.linalg.norm(warp_points(corners, estimated) - warp_points(corners, truth),
                                axis=1).mean())


def evaluate_pairs(method: Method, pairs: list[HomographyPair], thresholds=THRESHOLDS
                   ) -> dict[str, float]:
    errors, precisions, inliers, matches, times = [], [], [], [], []
    for pair in pairs:
        start = time.perf_counter()
        kps0, desc0 = method.detect(pair.image0)
        kps1, desc1 = method.detect(pair.image1)
        times.append((time.perf_counter() - start) / 2)
        idx0, idx1 = method.match(desc0, desc1)
        pts0, pts1 = kps0[idx0], kps1[idx1]
        matches.append(len(idx0))
        if len(idx0):
            reprojection = np.linalg.norm(warp_points(pts0, pair.homography) - pts1, axis=1)
            precisions.append(float((reprojection < 3.0).mean()))
        else:
            precisions.append(0.0)
        estimated, mask = None, None
        if len(idx0) >= 4:
            cv2.setRNGSeed(0)
            estimated, mask = cv2.findHomography(pts0, pts1, cv2.USAC_MAGSAC, 3.0,
                                                 maxIters=10000, confidence=0.9999)
        inliers.append(int(mask.sum()) if mask is not None else 0)
        height, width = pair.image0.shape[:2]
        errors.append(corner_error(estimated, pair.homography, height, width))
    errors = np.array(errors)
    result = {f"MHA@{t}": float((errors <= t).mean() * 100) for t in thresholds}
    result.update({"precision@3": float(np.mean(precisions) * 100),
                   "matches": float(np.mean(matches)), "inliers": float(np.mean(inliers)),
                   "pairs": len(pairs), "seconds_per_image": float(np.mean(times)),
                   "corner_errors": {p.name: float(e) for p, e in zip(pairs, errors)}})
    return result
