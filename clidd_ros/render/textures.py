"""Procedural textures with detail at every scale, fully determined by a seed.

Multi-octave value noise (random grids upsampled bicubically) gives the background; random
anti-aliased shapes (filled and outlined circles, ellipses, polygons, bars, line strokes) give
corners and edges for a detector. No image data from anywhere else is involved.
"""
from __future__ import annotations

import cv2
import numpy as np


def value_noise(height: int, width: int, rng: np.random.Generator, octaves: int = 7,
                base_cells: int = 4, persistence: float = 0.7) -> np.ndarray:
    """(H, W) float32 in [0, 1]: sum of upsampled random grids, finest grid 2**octaves finer."""
    total = np.zeros((height, width), np.float32)
    amplitude, norm = 1.0, 0.0
    for octave in range(octaves):
        cells = base_cells * 2 ** octave
        grid = rng.random((max(2, cells * height // max(height, width)) + 1,
                           max(2, cells * width // max(height, width)) + 1)).astype(np.float32)
        total += amplitude * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        norm += amplitude
        amplitude *= persistence
    total /= norm
    lo, hi = np.percentile(total, [1, 99])
    return np.clip((total - lo) / max(hi - lo, 1e-6), 0, 1)


def _colour(rng: np.random.Generator) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(0, 256, 3))


def draw_shapes(canvas: np.ndarray, rng: np.random.Generator, count: int) -> None:
    """Draw ``count`` random anti-aliased shapes on an (H, W, 3) uint8 canvas, in place."""
    height, width = canvas.shape[:2]
    scale = min(height, width)
    for _ in range(count):
        kind = rng.integers(0, 6)
        colour = _colour(rng)
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        size = int(scale * np.exp(rng.uniform(np.log(0.006), np.log(0.05))))
        thickness = -1 if rng.random() < 0.6 else int(rng.integers(1, 4))
        if kind == 0:
            cv2.circle(canvas, centre, max(size, 2), colour, thickness, cv2.LINE_AA)
        elif kind == 1:
            axes = (max(size, 2), max(int(size * rng.uniform(0.3, 1.0)), 1))
            cv2.ellipse(canvas, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour,
                        thickness, cv2.LINE_AA)
        elif kind in (2, 3):
            corners = 3 + int(rng.integers(0, 5)) if kind == 2 else 4
            angles = np.sort(rng.uniform(0, 2 * np.pi, corners))
            radii = size * rng.uniform(0.5, 1.5, corners)
            points = np.stack([centre[0] + radii * np.cos(angles),
                               centre[1] + radii * np.sin(angles)], axis=1)
            points = np.round(points).astype(np.int32)[None]
            if thickness < 0:
                cv2.fillPoly(canvas, points, colour, cv2.LINE_AA)
            else:
                cv2.polylines(canvas, points, True, colour, thickness, cv2.LINE_AA)
        elif kind == 4:
            end = (centre[0] + int(rng.integers(-3 * size, 3 * size + 1)),
                   centre[1] + int(rng.integers(-3 * size, 3 * size + 1)))
            cv2.line(canvas, centre, end, colour, int(rng.integers(1, 5)), cv2.LINE_AA)
        else:
            angle = float(rng.uniform(0, 180))
            box = cv2.boxPoints((centre, (size * 2.0, size * 0.5), angle))
            cv2.fillPoly(canvas, np.round(box).astype(np.int32)[None], colour, cv2.LINE_AA)


def procedural_texture(height: int, width: int, seed: int, shapes: int | None = None
                       ) -> np.ndarray:
    """(H, W, 3) uint8 RGB texture: coloured multi-scale noise under random shapes."""
    if height < 8 or width < 8:
        raise ValueError(f"texture must be at least 8x8, got {width}x{height}")
    rng = np.random.default_rng(seed)
    luminance = value_noise(height, width, rng)
    tint = np.stack([value_noise(height, width, rng, octaves=3) for _ in range(3)], axis=-1)
    base = 255 * (0.25 + 0.75 * luminance[..., None]) * (0.35 + 0.65 * tint)
    canvas = np.clip(base, 0, 255).astype(np.uint8)
    if shapes is None:
        shapes = height * width // 1500
    draw_shapes(canvas, rng, shapes)
    return canvas
