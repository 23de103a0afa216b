"""Training pairs: cached crops A with teacher outputs, B = warp(A) under a random homography,
photometric augmentation on both. All randomness comes from a seeded numpy Generator."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".bmp")


@dataclass(frozen=True)
class HomographyRanges:
    """Ranges of the random homography (stated in docs/training.md and each run's config)."""

    max_rotation_deg: float = 25.0
    scale: tuple[float, float] = (0.7, 1.4)
    max_perspective: float = 0.0015  # |h31|, |h32| in 1/px for a 256 px crop
    max_translation: float = 0.15  # fraction of the crop size
    max_shear: float = 0.15
    max_log_aspect: float = 0.1  # anisotropic scale, log of the x/y ratio


def list_images(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder not found: {folder}")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return files


def load_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot decode image {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def random_crops(image: np.ndarray, size: int, count: int, rng: np.random.Generator
                 ) -> list[np.ndarray]:
    """``count`` square crops of ``size`` px at random scales (the image resized so its short
    side is between size and 2 * size, never upscaled more than needed)."""
    crops = []
    height, width = image.shape[:2]
    for _ in range(count):
        short = rng.uniform(size, max(size, min(2 * size, min(height, width))))
        scale = short / min(height, width)
        target = (max(size, round(width * scale)), max(size, round(height * scale)))
        resized = cv2.resize(image, target,
                             interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        y = rng.integers(0, resized.shape[0] - size + 1)
        x = rng.integers(0, resized.shape[1] - size + 1)
        crops.append(np.ascontiguousarray(resized[y:y + size, x:x + size]))
    return crops


def random_homography(size: int, ranges: HomographyRanges, rng: np.random.Generator) -> np.ndarray:
    """A 3x3 homography about the crop centre: rotation, anisotropic scale, shear, perspective,
    translation (pixel-centre coordinates, as cv2.warpPerspective uses them)."""
    centre = (size - 1) / 2.0
    to_centre = np.array([[1, 0, -centre], [0, 1, -centre], [0, 0, 1]], dtype=np.float64)
    angle = np.deg2rad(rng.uniform(-ranges.max_rotation_deg, ranges.max_rotation_deg))
    scale = np.exp(rng.uniform(np.log(ranges.scale[0]), np.log(ranges.scale[1])))
    aspect = np.exp(rng.uniform(-ranges.max_log_aspect, ranges.max_log_aspect))
    shear = rng.uniform(-ranges.max_shear, ranges.max_shear)
    cos, sin = np.cos(angle), np.sin(angle)
    linear = np.array([[cos, -sin], [sin, cos]]) @ np.array([[scale * aspect, shear],
                                                              [0, scale / aspect]])
    affine = np.eye(3)
    affine[:2, :2] = linear
    affine[:2, 2] = rng.uniform(-ranges.max_translation, ranges.max_translation, 2) * size
    perspective = np.eye(3)
    perspective[2, :2] = rng.uniform(-ranges.max_perspective, ranges.max_perspective, 2)
    back = np.linalg.inv(to_centre)
    homography = back @ affine @ perspective @ to_centre
    return homography / homography[2, 2]


def warp_points(points: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """(N, 2) pixel points through a 3x3 homography."""
    if len(points) == 0:
        return points.reshape(0, 2)
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ homography.T
    return (homogeneous[:, :2] / homogeneous[:, 2:3]).astype(np.float32)


def photometric(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, gamma, blur and noise (uint8 RGB in, uint8 RGB out)."""
    out = image.astype(np.float32) / 255.0
    out = out ** float(np.exp(rng.uniform(-0.4, 0.4)))
    out = (out - 0.5) * float(rng.uniform(0.6, 1.4)) + 0.5 + float(rng.uniform(-0.2, 0.2))
    if rng.random() < 0.3:
        out = cv2.cvtColor(cv2.cvtColor(np.clip(out, 0, 1), cv2.COLOR_RGB2GRAY),
                           cv2.COLOR_GRAY2RGB)
    if rng.random() < 0.4:
        sigma = rng.uniform(0.3, 1.5)
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    if rng.random() < 0.5:
        out = out + rng.normal(0, rng.uniform(0.005, 0.04), out.shape).astype(np.float32)
    out = out.astype(np.float32)
    return (np.clip(out, 0, 1) * 255).astype(np.uint8)


def make_pair(crop: np.ndarray, keypoints: np.ndarray, ranges: HomographyRanges,
              rng: np.random.Generator):
    """(image A, image B, keypoints in B, visible mask, H) for one cached crop."""
    size = crop.shape[0]
    homography = random_homography(size, ranges, rng)
    warped = cv2.warpPerspective(crop, homography, (size, size), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT)
    keypoints_b = warp_points(keypoints, homography)
    margin = 2.0
    visible = np.all((keypoints_b >= margin) & (keypoints_b <= size - 1 - margin), axis=1)
    return photometric(crop, rng), photometric(warped, rng), keypoints_b, visible, homography
