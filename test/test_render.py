"""The exact ray-plane renderer: geometry, bilinear lookup, occlusion, depth, scenes."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from clidd_ros.render import (
    Camera,
    Pose,
    Scene,
    TexturedPlane,
    apply_homography,
    bilinear,
    homography_between,
    look_at,
    procedural_texture,
    quaternion_to_rotation,
    render,
    rotation_about,
    rotation_to_quaternion,
)
from clidd_ros.render.scenes import (
    default_camera,
    planar_scene,
    planar_trajectory,
    room_scene,
    room_trajectory,
)

CAMERA = Camera(64, 48, 50.0, 55.0, 31.3, 24.1)


def ramp_texture(rows=40, cols=60, a=2.0, b=3.0, c=10.0):
    """f(col, row) = a*col + b*row + c: bilinear interpolation reproduces it exactly."""
    r, q = np.mgrid[0:rows, 0:cols]
    return (a * q + b * r + c).astype(np.float32), (a, b, c)


def tilted_pose():
    return look_at((0.1, -0.3, 1.0), (0.25, 0.15, 0.0), up=(0, 1, 0))


def ground_plane(texture):
    return TexturedPlane((-1.5, -1.0, 0.0), (1, 0, 0), (0, 1, 0), 3.0, 2.0, texture)


def test_every_pixel_is_the_bilinear_texture_value_at_its_ray_hit():
    texture, (a, b, c) = ramp_texture()
    plane = ground_plane(texture)
    pose = tilted_pose()
    image, depth = render(Scene((plane,), background=-1.0), CAMERA, pose)
    assert np.isfinite(depth).all(), "the plane must fill the view for this check"
    # Texel coordinates of every pixel centre, from the inverse plane homography.
    ys, xs = np.mgrid[0:CAMERA.height, 0:CAMERA.width]
    pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    texels = apply_homography(np.linalg.inv(plane.homography(CAMERA, pose)), pixels)
    cols = np.clip(texels[:, 0], 0, texture.shape[1] - 1)
    rows = np.clip(texels[:, 1], 0, texture.shape[0] - 1)
    expected = (a * cols + b * rows + c).reshape(image.shape)
    np.testing.assert_allclose(image, expected, atol=2e-3)


def test_supersampling_averages_around_the_pixel_centre():
    texture, _ = ramp_texture()
    scene = Scene((ground_plane(texture),))
    fronto = Pose(np.diag([1.0, -1.0, -1.0]), (0.0, 0.0, 2.0))  # affine view of the plane
    single, _ = render(scene, CAMERA, fronto, supersample=1)
    averaged, _ = render(scene, CAMERA, fronto, supersample=4)
    np.testing.assert_allclose(averaged, single, atol=1e-3)


def test_depth_of_a_fronto_parallel_plane_and_background():
    plane = TexturedPlane((-0.2, -0.2, 0.0), (1, 0, 0), (0, 1, 0), 0.4, 0.4,
                          np.full((8, 8), 200.0))
    pose = Pose(np.diag([1.0, -1.0, -1.0]), (0.0, 0.0, 2.5))
    image, depth = render(Scene((plane,), background=7.0), CAMERA, pose)
    hit = np.isfinite(depth)
    np.testing.assert_allclose(depth[hit], 2.5, rtol=1e-12)
    assert (image[hit] == 200.0).all() and (image[~hit] == 7.0).all()
    # The 0.4 m square spans 0.4 / 2.5 * fx pixels across.
    assert abs(hit[CAMERA.height // 2].sum() - 0.4 / 2.5 * CAMERA.fx) <= 1.5


def test_the_nearest_plane_occludes_the_farther_one():
    far = TexturedPlane((-5, -5, 0.0), (1, 0, 0), (0, 1, 0), 10, 10, np.full((4, 4), 50.0))
    near = TexturedPlane((-0.1, -0.1, 1.0), (1, 0, 0), (0, 1, 0), 0.2, 0.2,
                         np.full((4, 4), 250.0))
    pose = Pose(np.diag([1.0, -1.0, -1.0]), (0.0, 0.0, 2.0))
    for order in ((far, near), (near, far)):
        image, depth = render(Scene(order), CAMERA, pose)
        centre = (CAMERA.height // 2, CAMERA.width // 2)
        assert image[centre] == 250.0 and depth[centre] == pytest.approx(1.0)
        assert image[0, 0] == 50.0 and depth[0, 0] == pytest.approx(2.0)


def test_rays_behind_the_camera_do_not_hit():
    plane = ground_plane(np.full((4, 4), 99.0))
    looking_up = Pose(np.diag([1.0, 1.0, 1.0]), (0.0, 0.0, 1.0))  # camera z = world +z
    image, depth = render(Scene((plane,), background=3.0), CAMERA, looking_up)
    assert np.isinf(depth).all() and (image == 3.0).all()


def test_homography_between_views_matches_projected_world_points():
    plane = ground_plane(np.zeros((4, 4)))
    pose_a, pose_b = tilted_pose(), look_at((-0.2, 0.1, 1.6), (0.1, 0.2, 0.0), up=(0, 1, 0))
    rng = np.random.default_rng(0)
    world = plane.plane_to_world(rng.uniform([0.5, 0.5], [2.5, 1.5], size=(50, 2)))
    pa, pb = pose_a.project(CAMERA, world), pose_b.project(CAMERA, world)
    h = homography_between(CAMERA, pose_a, pose_b, plane.origin, plane.u_axis, plane.v_axis)
    np.testing.assert_allclose(apply_homography(h, pa), pb, atol=1e-9)
    assert h[2, 2] == pytest.approx(1.0)


def test_texel_convention_pixel_centres_map_to_texel_centres():
    texture = np.zeros((20, 30), np.float32)
    plane = TexturedPlane((0, 0, 0), (1, 0, 0), (0, 1, 0), 3.0, 2.0, texture)
    np.testing.assert_allclose(plane.texel_to_plane([[0, 0], [29, 19]]),
                               [[0.05, 0.05], [2.95, 1.95]])
    h = plane.homography(CAMERA, tilted_pose())
    world = plane.plane_to_world(plane.texel_to_plane([[12.0, 7.0]]))
    np.testing.assert_allclose(apply_homography(h, [[12.0, 7.0]]),
                               tilted_pose().project(CAMERA, world), atol=1e-9)


def test_bilinear_clamps_at_the_border_and_handles_colour():
    texture = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert bilinear(texture, np.array([-5.0]), np.array([-5.0]))[0] == 0.0
    assert bilinear(texture, np.array([3.0]), np.array([2.0]))[0] == 11.0
    assert bilinear(texture, np.array([1.5]), np.array([0.5]))[0] == pytest.approx(3.5)
    colour = np.stack([texture, 2 * texture, 3 * texture], axis=-1)
    np.testing.assert_allclose(bilinear(colour, np.array([1.5]), np.array([0.5]))[0],
                               [3.5, 7.0, 10.5])


def test_quaternions_round_trip_and_follow_geometry_msgs_order():
    rng = np.random.default_rng(1)
    for _ in range(50):
        rotation = rotation_about(rng.normal(size=3), rng.uniform(-np.pi, np.pi))
        q = rotation_to_quaternion(rotation)
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(quaternion_to_rotation(q), rotation, atol=1e-12)
    half = np.sin(np.pi / 4)
    np.testing.assert_allclose(rotation_to_quaternion(rotation_about((0, 0, 1), np.pi / 2)),
                               [0, 0, half, half], atol=1e-12)


def test_look_at_builds_an_optical_frame():
    pose = look_at((0, 0, 1), (1, 0, 1))
    np.testing.assert_allclose(pose.rotation[:, 2], [1, 0, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(pose.rotation[:, 1], [0, 0, -1], atol=1e-12)  # y down
    assert np.linalg.det(pose.rotation) == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [
    lambda: Pose(np.eye(3) * 2, (0, 0, 0)),
    lambda: Pose(np.diag([1.0, 1.0, -1.0]), (0, 0, 0)),
    lambda: TexturedPlane((0, 0, 0), (1, 0, 0), (1, 0, 0), 1, 1, np.zeros((4, 4))),
    lambda: TexturedPlane((0, 0, 0), (1, 0, 0), (0, 1, 0), 1, 1, np.zeros((1, 4))),
    lambda: TexturedPlane((0, 0, 0), (2, 0, 0), (0, 1, 0), 1, 1, np.zeros((4, 4))),
    lambda: Camera(10, 10, -1, 1, 5, 5),
    lambda: look_at((0, 0, 0), (0, 0, 0)),
    lambda: Scene(()),
])
def test_invalid_geometry_is_refused(bad):
    with pytest.raises(ValueError):
        bad()


def test_procedural_textures_are_seeded_and_detailed():
    a, b = procedural_texture(256, 256, seed=3), procedural_texture(256, 256, seed=3)
    c = procedural_texture(256, 256, seed=4)
    assert a.shape == (256, 256, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    gray = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(gray, 1000, 0.01, 4)
    assert corners is not None and len(corners) > 150
    # Detail at several scales: fine (3x3 Laplacian) and coarse (blurred) structure.
    assert cv2.Laplacian(gray, cv2.CV_32F).std() > 5
    assert cv2.GaussianBlur(gray, (0, 0), 8).std() > 10


def test_planar_trajectory_always_sees_the_ground_and_moves_a_few_pixels():
    camera = default_camera()
    scene, poses = planar_scene(), planar_trajectory(20)
    ground = scene.planes[0]
    for pose in poses[:: len(poses) - 1]:
        _, depth = render(scene, camera, pose)
        assert np.isfinite(depth).all()
    centre = [[camera.cx, camera.cy]]
    steps = [np.linalg.norm(apply_homography(
        ground.homography(camera, b) @ np.linalg.inv(ground.homography(camera, a)), centre)
        - centre) for a, b in zip(poses, poses[1:])]
    assert 2.0 < min(steps) and max(steps) < 15.0


def test_room_has_depth_variety():
    camera = default_camera(80, 60)
    _, depth = render(room_scene(), camera, room_trajectory(10)[0])
    assert np.isfinite(depth).all()
    assert depth.max() / depth.min() > 2.0
