"""The committed fixture bags: size, topics, stamps, and that the ground truth is right."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from bag_helpers import BAGS, FIXTURE_BAGS, read_topic, stamp_ns, topic_counts

from clidd_ros.bagio.messages import matrix_from_message
from clidd_ros.bagtools import fixtures
from clidd_ros.render import (
    Pose,
    Scene,
    TexturedPlane,
    apply_homography,
    quaternion_to_rotation,
    render,
    to_uint8,
)
from clidd_ros.render.scenes import default_camera, planar_scene, room_scene
from msg_adapters import compressed_to_numpy, image_to_numpy

PLANAR = BAGS / "planar_flight"
ROOM = BAGS / "textured_room"


def poses(bag):
    out = []
    for _, msg in read_topic(bag, fixtures.POSE_TOPIC):
        q = msg.pose.orientation
        p = msg.pose.position
        out.append(Pose(quaternion_to_rotation([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z]))
    return out


@pytest.fixture(scope="module")
def planar_frames():
    return [image_to_numpy(msg).copy() for _, msg in read_topic(PLANAR, fixtures.MONO_TOPIC)]


@pytest.fixture(scope="module")
def homographies():
    return [matrix_from_message(msg) for _, msg in read_topic(PLANAR,
                                                               fixtures.HOMOGRAPHY_TOPIC)]


@pytest.mark.parametrize("name", FIXTURE_BAGS)
def test_fixture_bag_is_small_and_complete(name):
    bag = BAGS / name
    size = sum(f.stat().st_size for f in bag.iterdir())
    assert size <= 5 * 1024 * 1024, f"{name} is {size / 1e6:.1f} MB"
    assert {f.name for f in bag.iterdir()} == {"metadata.yaml", f"{name}.mcap"}
    counts = topic_counts(bag)
    frames = fixtures.FIXTURES[name][1]
    expected = {fixtures.MONO_TOPIC, fixtures.COMPRESSED_TOPIC, fixtures.INFO_TOPIC,
                fixtures.POSE_TOPIC}
    if name == "planar_flight":
        expected |= {fixtures.COLOR_TOPIC, fixtures.HOMOGRAPHY_TOPIC}
    assert counts == {topic: frames for topic in expected}


@pytest.mark.parametrize("name", FIXTURE_BAGS)
def test_stamps_rate_and_camera_info(name):
    bag = BAGS / name
    rate = fixtures.FIXTURES[name][2]
    images = read_topic(bag, fixtures.MONO_TOPIC)
    infos = read_topic(bag, fixtures.INFO_TOPIC)
    camera = default_camera()
    for k, ((t_img, img), (t_info, info)) in enumerate(zip(images, infos)):
        expected = fixtures.START_NS + round(k * 1e9 / rate)
        assert t_img == t_info == stamp_ns(img.header) == stamp_ns(info.header) == expected
        assert img.header.frame_id == info.header.frame_id == fixtures.FRAME_ID
        assert (info.width, info.height) == (img.width, img.height) == (320, 240)
        np.testing.assert_allclose(info.k.reshape(3, 3), [[camera.fx, 0, camera.cx],
                                                          [0, camera.fy, camera.cy], [0, 0, 1]])


def test_color_mono_and_jpeg_copies_agree():
    colour = read_topic(PLANAR, fixtures.COLOR_TOPIC)
    jpeg = read_topic(PLANAR, fixtures.COMPRESSED_TOPIC)
    mono = read_topic(PLANAR, fixtures.MONO_TOPIC)
    for (_, c), (_, j), (_, m) in zip(colour, jpeg, mono):
        rgb = image_to_numpy(c)
        assert c.encoding == "rgb8" and m.encoding == "mono8"
        np.testing.assert_array_equal(cv2.cvtColor(np.ascontiguousarray(rgb),
                                                   cv2.COLOR_RGB2GRAY), image_to_numpy(m))
        assert j.format == "rgb8; jpeg compressed bgr8"
        assert cv2.PSNR(compressed_to_numpy(j), np.ascontiguousarray(rgb)) > 28


@pytest.mark.parametrize("name,scene", [("planar_flight", planar_scene),
                                        ("textured_room", room_scene)])
def test_bag_pixels_are_the_renderer_output_at_the_stored_poses(name, scene):
    """Provenance: the committed frames are exactly what the renderer gives at the poses."""
    bag = BAGS / name
    stored = read_topic(bag, fixtures.MONO_TOPIC)
    camera, world = default_camera(), scene()
    all_poses = poses(bag)
    for k in (0, len(stored) - 1):
        rgb = to_uint8(render(world, camera, all_poses[k], fixtures.SUPERSAMPLE)[0])
        diff = np.abs(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(int)
                      - image_to_numpy(stored[k][1]).astype(int))
        assert diff.max() <= 1 and diff.mean() < 0.01


def test_stored_homographies_map_a_rendered_texture_point_correctly(homographies):
    """Render the ground with a single bright dot at the stored poses: the stored H_k must
    carry the dot's centroid in frame k onto its centroid in frame 0."""
    ground = planar_scene().planes[0]
    texture = np.zeros(ground.texture.shape[:2], np.float32)
    dot_texel = (texture.shape[1] // 2 + 40, texture.shape[0] // 2 - 30)
    cv2.circle(texture, dot_texel, 6, 255.0, -1, cv2.LINE_AA)
    dot = Scene((TexturedPlane(ground.origin, ground.u_axis, ground.v_axis, ground.width_m,
                               ground.height_m, texture),))
    camera = default_camera()
    all_poses = poses(PLANAR)

    def centroid(pose):
        image, _ = render(dot, camera, pose, supersample=2)
        ys, xs = np.mgrid[0:image.shape[0], 0:image.shape[1]]
        assert image.sum() > 0, "the dot must be in view"
        return np.array([(xs * image).sum(), (ys * image).sum()]) / image.sum()

    c0 = centroid(all_poses[0])
    np.testing.assert_allclose(homographies[0], np.eye(3), atol=1e-12)
    for k in (5, 12, len(all_poses) - 1):
        ck = centroid(all_poses[k])
        assert np.linalg.norm(ck - c0) > 10, "the dot should move in the image"
        error = np.linalg.norm(apply_homography(homographies[k], [ck])[0] - c0)
        assert error < 0.1, f"frame {k}: stored homography misses by {error:.3f} px"


def test_stored_homographies_align_the_stored_frames(planar_frames, homographies):
    """Warping frame k into frame 0 with the stored H_k reproduces frame 0 where they overlap;
    the neighbouring frame's homography does not."""
    first = planar_frames[0].astype(np.float32)
    size = (first.shape[1], first.shape[0])

    def error(k, h):
        warped = cv2.warpPerspective(planar_frames[k].astype(np.float32), h, size,
                                     flags=cv2.INTER_LINEAR, borderValue=-1)
        valid = cv2.erode((warped >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        assert valid.mean() > 0.3
        return np.abs(warped - first)[valid].mean()

    for k in (1, 8, len(planar_frames) - 1):
        right = error(k, homographies[k])
        wrong = error(k, homographies[k - 1])
        assert right < 2.0 and wrong > 5 * right, (k, right, wrong)
