"""Rendered 3D training pairs: exact correspondences, occlusion, the cache and the trainer."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from clidd_ros.render import Camera, Scene, TexturedPlane, look_at, procedural_texture, render
from clidd_ros.training.parallax import ParallaxPair, correspondences, random_pair
from clidd_ros.training.teacher import ParallaxCache

PHOTOS = [procedural_texture(240, 320, seed=s) for s in range(3)]


def _pair(scene: Scene, camera: Camera, pose_a, pose_b) -> ParallaxPair:
    image_a, depth_a = render(scene, camera, pose_a)
    image_b, depth_b = render(scene, camera, pose_b)
    return ParallaxPair(image_a.astype(np.uint8), image_b.astype(np.uint8), depth_a, depth_b,
                        camera, pose_a, pose_b)


def test_points_on_a_wall_move_as_the_geometry_says_and_a_panel_hides_some():
    camera = Camera.from_fov(96, 96, 60.0)
    wall = TexturedPlane((5.0, 4.0, 5.5), (0, -1, 0), (0, 0, -1), 8.0, 8.0, PHOTOS[0])
    # a panel at 2.5 m, left of the view centre in A (world +y is image left)
    panel = TexturedPlane((2.5, 0.9, 2.0), (0, -1, 0), (0, 0, -1), 0.6, 1.0, PHOTOS[1])
    pose_a = look_at((0.0, 0.0, 1.5), (5.0, 0.0, 1.5))
    pose_b = look_at((0.0, -0.5, 1.5), (5.0, -0.5, 1.5))  # 0.5 m to the right, same heading
    pair = _pair(Scene((wall, panel)), camera, pose_a, pose_b)
    # Pure sideways translation to the right: a point at depth z moves fx * 0.5 / z px to
    # the left in B's image; wall points 5 m away by fx / 10.
    wall_point = np.array([[70.0, 30.0]])
    moved, visible = correspondences(pair, wall_point)
    assert visible[0]
    np.testing.assert_allclose(moved[0], [70.0 - camera.fx * 0.5 / 5.0, 30.0], atol=1e-3)
    # A panel point (2.5 m) moves twice as far: parallax against the wall.
    in_a = pose_a.project(camera, np.array([[2.5, 0.6, 1.5]]))
    moved, visible = correspondences(pair, in_a)
    assert visible[0]
    np.testing.assert_allclose(moved[0] - in_a[0], [-camera.fx * 0.5 / 2.5, 0.0], atol=1e-3)
    # The wall point behind the panel point (2.5, 0.8) as B sees it: B's ray through the
    # panel reaches the wall at y = 2.1, which A sees past the panel's edge (y 0.9).
    hidden = pose_b.project(camera, np.array([[2.5, 0.8, 1.5]]))
    behind = np.array([[5.0, 2.1, 1.5]])
    np.testing.assert_allclose(pose_b.project(camera, behind), hidden, atol=1e-6)
    wall_in_a = pose_a.project(camera, behind)
    col, row = np.rint(wall_in_a[0]).astype(int)
    assert pair.depth_a[row, col] == pytest.approx(5.0)  # A sees the wall there
    _, visible = correspondences(pair, wall_in_a)
    assert not visible[0]
    # Out of B's view, and on A's panel edge (mixed depths): not visible either.
    _, visible = correspondences(pair, np.array([[2.0, 48.0]]))
    assert not visible[0]
    edge = pose_a.project(camera, np.array([[2.5, 0.9, 1.5]]))  # the panel's left edge
    _, visible = correspondences(pair, edge)
    assert not visible[0]


def test_random_pairs_are_cycle_consistent_and_look_alike_where_visible():
    rng = np.random.default_rng(1)
    pair = random_pair(PHOTOS, 96, rng)
    assert pair.image_a.shape == pair.image_b.shape == (96, 96, 3)
    assert pair.image_a.dtype == np.uint8
    ys, xs = np.mgrid[4:92:3, 4:92:3]
    points = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    moved, visible = correspondences(pair, points)
    assert 0.3 < visible.mean() < 1.0  # parallax: some points are hidden or leave the view
    back = ParallaxPair(pair.image_b, pair.image_a, pair.depth_b, pair.depth_a, pair.camera,
                        pair.pose_b, pair.pose_a)
    returned, seen = correspondences(back, moved[visible])
    assert seen.mean() > 0.9
    np.testing.assert_allclose(returned[seen], points[visible][seen], atol=0.6)  # rounding
    a = pair.image_a[points[visible, 1].astype(int), points[visible, 0].astype(int)]
    b = pair.image_b[np.rint(moved[visible, 1]).astype(int),
                     np.rint(moved[visible, 0]).astype(int)]
    assert np.median(np.abs(a.astype(int) - b.astype(int))) < 20  # same surface point
    again = random_pair(PHOTOS, 96, np.random.default_rng(1))
    np.testing.assert_array_equal(again.image_b, pair.image_b)  # deterministic


def _parallax_cache(path, size=64, pairs=3) -> None:
    rng = np.random.default_rng(0)
    images, images_b, kps, kps_b, visible, desc, counts = [], [], [], [], [], [], []
    for _ in range(pairs):
        pair = random_pair(PHOTOS, size, rng)
        points = rng.uniform(4, size - 4, (40, 2)).astype(np.float32)
        moved, seen = correspondences(pair, points)
        images.append(pair.image_a)
        images_b.append(pair.image_b)
        kps.append(points)
        kps_b.append(moved)
        visible.append(seen)
        desc.append(F.normalize(torch.randn(40, 128), dim=1).numpy().astype(np.float16))
        counts.append(40)
    np.savez(path, crops=np.stack(images), crops_b=np.stack(images_b), counts=np.array(counts),
             keypoints=np.concatenate(kps), descriptors=np.concatenate(desc),
             keypoints_b=np.concatenate(kps_b), visible=np.concatenate(visible),
             crop_size=size, seed=0)


def test_the_cache_reads_back_what_was_stored(tmp_path):
    _parallax_cache(tmp_path / "p.npz")
    cache = ParallaxCache(str(tmp_path / "p.npz"))
    assert len(cache) == 3 and cache.crop_size == 64
    image_a, image_b, keypoints, descriptors, keypoints_b, visible = cache[1]
    assert image_a.shape == image_b.shape == (64, 64, 3)
    assert keypoints.shape == keypoints_b.shape == (40, 2) and visible.shape == (40,)
    assert descriptors.dtype == np.float32
    np.savez(tmp_path / "crops.npz", crops=np.zeros((1, 64, 64, 3), np.uint8),
             counts=np.array([0]), keypoints=np.zeros((0, 2)), descriptors=np.zeros((0, 128)),
             crop_size=64, seed=0)
    with pytest.raises(ValueError, match="holds crops only"):
        ParallaxCache(str(tmp_path / "crops.npz"))


@pytest.mark.slow
def test_training_mixes_rendered_pairs_in_and_refuses_another_size(tmp_path):
    from clidd_ros.training.trainer import TrainConfig, train

    rng = np.random.default_rng(0)
    crops = (rng.random((2, 64, 64, 3)) * 255).astype(np.uint8)
    points = rng.uniform(8, 56, (80, 2)).astype(np.float32)
    descriptors = F.normalize(torch.randn(80, 128), dim=1).numpy().astype(np.float16)
    np.savez(tmp_path / "crops.npz", crops=crops, counts=np.array([40, 40]), keypoints=points,
             descriptors=descriptors, crop_size=64, seed=0)
    _parallax_cache(tmp_path / "parallax.npz")
    cfg = TrainConfig(variant="A48", cache=str(tmp_path / "crops.npz"), out=str(tmp_path / "run"),
                      iterations=8, batch_size=2, threads=1,
                      parallax_cache=str(tmp_path / "parallax.npz"), parallax_fraction=1.0)
    train(cfg)
    log = np.genfromtxt(tmp_path / "run" / "log.csv", delimiter=",", names=True)
    assert len(log) == 8 and np.isfinite(log["ds"]).all() and (log["ds"] > 0).all()
    _parallax_cache(tmp_path / "other.npz", size=96, pairs=1)
    cfg.parallax_cache, cfg.out = str(tmp_path / "other.npz"), str(tmp_path / "run2")
    with pytest.raises(ValueError, match="a batch needs one size"):
        train(cfg)
