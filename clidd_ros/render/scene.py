"""Exact ray-plane rendering of textured rectangles.

Every pixel's ray (through the pixel centre, or through ``supersample`` x ``supersample``
evenly spaced points of the pixel whose mean is the centre) is intersected with every plane;
the nearest hit in front of the camera takes the texture value there by bilinear lookup.
Texture convention: texel (col j, row i) has its centre at plane coordinates
a = (j + 0.5) * width_m / tex_w, b = (i + 0.5) * height_m / tex_h.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Camera, Pose, plane_to_image_homography


@dataclass(frozen=True)
class TexturedPlane:
    """The rectangle origin + a*u_axis + b*v_axis, 0 <= a <= width_m, 0 <= b <= height_m."""

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    width_m: float
    height_m: float
    texture: np.ndarray  # (th, tw) or (th, tw, 3), uint8 or float

    def __post_init__(self):
        origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        u_axis = np.asarray(self.u_axis, dtype=np.float64).reshape(3)
        v_axis = np.asarray(self.v_axis, dtype=np.float64).reshape(3)
        if not np.isclose(np.linalg.norm(u_axis), 1) or not np.isclose(np.linalg.norm(v_axis), 1):
            raise ValueError("plane u_axis and v_axis must be unit vectors")
        if abs(float(u_axis @ v_axis)) > 1e-9:
            raise ValueError("plane u_axis and v_axis must be orthogonal")
        if self.width_m <= 0 or self.height_m <= 0:
            raise ValueError(f"plane size must be positive, got {self.width_m} x {self.height_m}")
        texture = np.asarray(self.texture)
        if texture.ndim not in (2, 3) or (texture.ndim == 3 and texture.shape[2] != 3) or \
                min(texture.shape[:2]) < 2:
            raise ValueError(f"texture must be (H, W) or (H, W, 3) with H, W >= 2, "
                             f"got shape {texture.shape}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "u_axis", u_axis)
        object.__setattr__(self, "v_axis", v_axis)
        object.__setattr__(self, "texture", texture.astype(np.float32))

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u_axis, self.v_axis)

    @property
    def texel_size(self) -> tuple[float, float]:
        """Metres per texel along u and v."""
        return (self.width_m / self.texture.shape[1], self.height_m / self.texture.shape[0])

    def texel_to_plane(self, texels: np.ndarray) -> np.ndarray:
        """(N, 2) texel coordinates (col, row) -> (N, 2) plane coordinates (a, b) in metres."""
        return (np.asarray(texels, dtype=np.float64) + 0.5) * np.array(self.texel_size)

    def plane_to_world(self, ab: np.ndarray) -> np.ndarray:
        ab = np.asarray(ab, dtype=np.float64).reshape(-1, 2)
        return self.origin + ab[:, :1] * self.u_axis + ab[:, 1:] * self.v_axis

    def homography(self, camera: Camera, pose: Pose) -> np.ndarray:
        """3x3 H: pixel ~ H @ (col, row, 1) for texel coordinates of this plane."""
        su, sv = self.texel_size
        texel_to_ab = np.array([[su, 0.0, 0.5 * su], [0.0, sv, 0.5 * sv], [0.0, 0.0, 1.0]])
        return plane_to_image_homography(camera, pose, self.origin, self.u_axis,
                                         self.v_axis) @ texel_to_ab

    def sample(self, ab: np.ndarray) -> np.ndarray:
        """Bilinear texture lookup at (N, 2) plane coordinates -> (N,) or (N, 3) float32."""
        su, sv = self.texel_size
        cols = ab[:, 0] / su - 0.5
        rows = ab[:, 1] / sv - 0.5
        return bilinear(self.texture, cols, rows)


def bilinear(texture: np.ndarray, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``texture`` at float (cols, rows); coordinates are clamped to
    the texel centres at the border (edge texels extend to the rectangle's edge)."""
    th, tw = texture.shape[:2]
    cols = np.clip(cols, 0.0, tw - 1.0)
    rows = np.clip(rows, 0.0, th - 1.0)
    c0 = np.minimum(np.floor(cols).astype(np.int64), tw - 2)
    r0 = np.minimum(np.floor(rows).astype(np.int64), th - 2)
    fc = (cols - c0).astype(np.float32)
    fr = (rows - r0).astype(np.float32)
    if texture.ndim == 3:
        fc, fr = fc[:, None], fr[:, None]
    top = texture[r0, c0] * (1 - fc) + texture[r0, c0 + 1] * fc
    bottom = texture[r0 + 1, c0] * (1 - fc) + texture[r0 + 1, c0 + 1] * fc
    return top * (1 - fr) + bottom * fr


@dataclass(frozen=True)
class Scene:
    planes: tuple[TexturedPlane, ...]
    background: float = 0.0

    def __post_init__(self):
        planes = tuple(self.planes)
        if not planes:
            raise ValueError("a scene needs at least one plane")
        channels = {p.texture.ndim for p in planes}
        if len(channels) != 1:
            raise ValueError("all textures of a scene must be gray, or all RGB")
        object.__setattr__(self, "planes", planes)

    @property
    def is_color(self) -> bool:
        return self.planes[0].texture.ndim == 3


def pixel_rays(camera: Camera, pose: Pose, supersample: int = 1) -> np.ndarray:
    """World ray directions (H, W, S*S, 3), scaled so that their camera-frame z is 1."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    ys, xs = np.meshgrid(np.arange(camera.height, dtype=np.float64),
                         np.arange(camera.width, dtype=np.float64), indexing="ij")
    oy, ox = np.meshgrid(offsets, offsets, indexing="ij")
    px = xs[..., None] + ox.reshape(-1)
    py = ys[..., None] + oy.reshape(-1)
    cam = np.stack([(px - camera.cx) / camera.fx, (py - camera.cy) / camera.fy,
                    np.ones_like(px)], axis=-1)
    return cam @ pose.rotation.T


def render(scene: Scene, camera: Camera, pose: Pose, supersample: int = 1
           ) -> tuple[np.ndarray, np.ndarray]:
    """Render -> (image float32 (H, W) or (H, W, 3) in texture units, depth float64 (H, W)).

    Depth is the camera-frame z of the hit through the pixel centre region (mean over the
    sub-samples that hit); pixels with no hit get ``scene.background`` and depth inf.
    """
    rays = pixel_rays(camera, pose, supersample).reshape(-1, 3)
    best_t = np.full(len(rays), np.inf)
    best_plane = np.full(len(rays), -1, dtype=np.int64)
    best_ab = np.zeros((len(rays), 2))
    for index, plane in enumerate(scene.planes):
        denom = rays @ plane.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((plane.origin - pose.position) @ plane.normal) / denom
        hit = np.isfinite(t) & (t > 1e-9) & (t < best_t)
        points = pose.position + t[hit][:, None] * rays[hit]
        ab = np.stack([(points - plane.origin) @ plane.u_axis,
                       (points - plane.origin) @ plane.v_axis], axis=1)
        inside = (ab[:, 0] >= 0) & (ab[:, 0] <= plane.width_m) & \
                 (ab[:, 1] >= 0) & (ab[:, 1] <= plane.height_m)
        rows = np.flatnonzero(hit)[inside]
        best_t[rows] = t[rows]
        best_plane[rows] = index
        best_ab[rows] = ab[inside]
    shape = (len(rays), 3) if scene.is_color else (len(rays),)
    values = np.full(shape, scene.background, dtype=np.float32)
    for index, plane in enumerate(scene.planes):
        rows = np.flatnonzero(best_plane == index)
        values[rows] = plane.sample(best_ab[rows])
    samples = supersample * supersample
    image = values.reshape(camera.height, camera.width, samples, *shape[1:]).mean(axis=2)
    t = best_t.reshape(camera.height, camera.width, samples)
    hits = np.isfinite(t)
    with np.errstate(invalid="ignore"):
        depth = np.where(hits.any(axis=2), np.where(hits, t, 0).sum(axis=2) /
                         np.maximum(hits.sum(axis=2), 1), np.inf)
    return image.astype(np.float32), depth


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Round a float render in [0, 255] to uint8."""
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
