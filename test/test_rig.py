"""clidd_ros.rig without ROS: rig parameters, set assembly, and batched extraction equal to
extraction image by image (the shipped A48 on rendered rig frames)."""
from __future__ import annotations

import numpy as np
import pytest

from clidd_ros.bagio.messages import TYPES
from clidd_ros.bagtools import fixtures
from clidd_ros.pipeline import ExtractorSettings, FeaturePipeline, FrameResult, MalformedInput
from clidd_ros.rig import (
    RigError,
    RigSync,
    batch_input,
    extract_batch,
    parse_cameras,
    parse_pairs,
)
from msg_adapters import numpy_to_image

IMAGE = TYPES["sensor_msgs/msg/Image"]
CAMS = ("cam0", "cam1", "cam2")


# ------------------------------------------------------------------------- parameters

def test_camera_names_are_checked_with_the_reason():
    assert parse_cameras([""]) == ("",)
    assert parse_cameras(["cam0", "front_left"]) == ("cam0", "front_left")
    for values, words in [
        ([], "empty"),
        (["cam0", ""], "only allowed alone"),
        (["cam0", "cam1", "cam0"], "'cam0' given more than once"),
        (["cam/0"], "'cam/0' is not a camera name"),
        (["0cam"], "'0cam' is not a camera name"),
        (["cam__0"], "'cam__0' is not a camera name"),
    ]:
        with pytest.raises(RigError, match=words):
            parse_cameras(values)


def test_pairs_are_checked_against_the_cameras():
    assert parse_pairs(["cam0:cam1", "cam0:cam2", ""], CAMS) == (("cam0", "cam1"),
                                                                  ("cam0", "cam2"))
    assert parse_pairs([""], CAMS) == ()
    for values, words in [
        (["cam0:cam9"], "'cam9', which is not among cameras"),
        (["cam0-cam1"], "not of the form CAMERA:CAMERA"),
        (["cam0:cam1:cam2"], "not of the form"),
        (["cam1:cam1"], "with itself"),
        (["cam0:cam1", "cam1:cam0"], "given twice"),
    ]:
        with pytest.raises(RigError, match=words):
            parse_pairs(values, CAMS)


# ------------------------------------------------------------------------- sets

def stamps(frame_sets):
    return [(s.stamp, list(s.frames), s.complete) for s in frame_sets]


def test_frames_within_slop_form_one_complete_set_in_camera_order():
    sync = RigSync(CAMS, slop=0.01, timeout=0.5)
    assert sync.add("cam2", 1.000, "c", arrived=0.0) == []
    assert sync.add("cam0", 1.004, "a", arrived=0.0) == []
    (done,) = sync.add("cam1", 0.995, "b", arrived=0.0)
    assert stamps([done]) == [(1.000, ["cam0", "cam1", "cam2"], True)]
    assert [f.item for f in done.frames.values()] == ["a", "b", "c"]
    assert sync.waiting == 0


def test_a_frame_outside_slop_or_a_second_one_of_a_camera_opens_a_new_set():
    sync = RigSync(CAMS, slop=0.01, timeout=0.5)
    sync.add("cam0", 1.0, 0, arrived=0.0)
    sync.add("cam0", 1.005, 1, arrived=0.0)  # cam0 is already in the first set
    sync.add("cam1", 1.02, 2, arrived=0.0)  # too far from both
    assert sync.waiting == 3
    (first,) = sync.expire(now=0.5)[:1]
    assert first.stamp == 1.0 and not first.complete


def test_a_set_leaves_unsynced_once_its_missing_camera_has_moved_on():
    """cam2's frame for t = 1.0 was lost: its next frame (t = 1.1) shows it never comes, so
    the set leaves at once, before the complete set of t = 1.1."""
    sync = RigSync(CAMS, slop=0.01, timeout=10.0)
    sync.add("cam0", 1.0, "a0", arrived=0.0)
    sync.add("cam1", 1.0, "b0", arrived=0.0)
    sync.add("cam0", 1.1, "a1", arrived=0.0)
    sync.add("cam1", 1.1, "b1", arrived=0.0)
    left = sync.add("cam2", 1.1, "c1", arrived=0.0)
    assert stamps(left) == [(1.0, ["cam0", "cam1"], False),
                            (1.1, ["cam0", "cam1", "cam2"], True)]


def test_timeout_expire_and_drain_account_for_every_frame():
    sync = RigSync(CAMS, slop=0.01, timeout=0.2, max_open=2)
    sync.add("cam0", 1.0, None, arrived=10.0)
    sync.add("cam1", 2.0, None, arrived=10.1)
    assert sync.expire(now=10.15) == []
    assert stamps(sync.expire(now=10.25)) == [(1.0, ["cam0"], False)]
    sync.add("cam0", 3.0, None, arrived=10.2)
    # a third open set pushes the oldest out (max_open = 2)
    assert stamps(sync.add("cam0", 4.0, None, arrived=10.2)) == [(2.0, ["cam1"], False)]
    assert stamps(sync.drain()) == [(3.0, ["cam0"], False), (4.0, ["cam0"], False)]
    assert sync.waiting == 0
    with pytest.raises(RigError, match="'cam7' is not one of"):
        sync.add("cam7", 1.0, None)


def test_a_single_camera_rig_passes_every_frame_through_at_once():
    sync = RigSync(("cam0",), slop=0.0, timeout=0.1)
    for k in range(3):
        (done,) = sync.add("cam0", float(k), k, arrived=0.0)
        assert done.complete and done.frames["cam0"].item == k


# ------------------------------------------------------------------------- batches

@pytest.fixture(scope="module")
def rig_images():
    """Frame 0 of each camera of the 4-camera rig fixture, rendered (no bag needed)."""
    return fixtures.render_rig_frame("rig_room", 0, width=160, height=128)


@pytest.fixture(scope="module")
def shipped():
    return ExtractorSettings(device="cpu", max_keypoints=300).build()


def assert_same_features(batched, single, atol: float = 1e-4, position_tol: float = 1e-3
                         ) -> None:
    """The same keypoints with the same scores and descriptors (to ``atol``), in any order
    among equal scores: a batched convolution sums in another order, so two keypoints whose
    scores agree to ~1e-6 may trade places, or trade the last place of max_keypoints. The same
    keypoint is the same pixel, or for sub-pixel ones (the default) a position within
    ``position_tol`` px: their soft-argmax is of logits that differ by float rounding."""
    distance = np.abs(batched.keypoints[:, None] - single.keypoints[None]).max(axis=2)
    nearest = distance.argmin(axis=1) if distance.size else np.empty(0, np.int64)
    pairs = [(i, j) for i, j in enumerate(nearest) if distance[i, j] <= position_tol]
    rows_a = np.array([i for i, _ in pairs], np.int64)
    rows_b = np.array([j for _, j in pairs], np.int64)
    assert len(np.unique(rows_b)) == len(rows_b)  # one partner each
    for features, rows in ((batched, rows_a), (single, rows_b)):
        only = np.setdiff1d(np.arange(len(features.keypoints)), rows)
        cut = features.scores.min()  # only at the max_keypoints cut, only on a tie
        assert np.all(np.abs(features.scores[only] - cut) <= atol), features.keypoints[only]
    assert len(pairs) >= 0.99 * len(single.keypoints)
    np.testing.assert_allclose(batched.scores[rows_a], single.scores[rows_b], atol=atol)
    np.testing.assert_allclose(batched.descriptors[rows_a], single.descriptors[rows_b],
                               atol=atol)


def test_batched_features_equal_features_of_each_image_alone(rig_images, shipped):
    assert len(rig_images) == 4
    result = extract_batch(shipped, [batch_input(shipped, image) for image in rig_images])
    assert result.batch_sizes == [4]
    for image, batched in zip(rig_images, result.features, strict=True):
        single = shipped(image)
        assert len(single) > 50
        assert_same_features(batched, single)
        assert batched.image_size == single.image_size
        assert batched.timings_ms["total"] == result.total_ms > 0
    # different cameras see different things: the batch did not mix them up
    assert not np.array_equal(result.features[0].keypoints, result.features[1].keypoints)


def test_cameras_of_different_sizes_go_in_one_batch_per_size(rig_images, shipped):
    """Two sizes (one resized to the network size on the way, as the single path does)."""
    import cv2

    images = [rig_images[0], cv2.resize(rig_images[1], (200, 150)), rig_images[2],
              cv2.resize(rig_images[3], (200, 150))]
    result = extract_batch(shipped, [batch_input(shipped, image) for image in images])
    assert result.batch_sizes == [2, 2]
    for image, batched in zip(images, result.features, strict=True):
        assert_same_features(batched, shipped(image))


def test_process_set_counts_a_bad_image_alone_and_packs_each_header(rig_images):
    # shipped weights: random ones give near-flat scores, whose ties batching can reorder
    pipeline = FeaturePipeline(ExtractorSettings(device="cpu", max_keypoints=64))
    msgs = []
    for k, image in enumerate(rig_images[:3]):
        header = TYPES["std_msgs/msg/Header"](
            stamp=TYPES["builtin_interfaces/msg/Time"](sec=5, nanosec=k), frame_id=f"cam{k}")
        msgs.append(numpy_to_image(image, "mono8", header, msg_cls=IMAGE))
    msgs[1].encoding = "16UC7"
    result = pipeline.process_set(msgs)
    good, bad, other = result.outcomes
    assert isinstance(bad, MalformedInput) and "16UC7" in str(bad)
    assert isinstance(good, FrameResult) and isinstance(other, FrameResult)
    assert (good.header.frame_id, other.header.frame_id) == ("cam0", "cam2")
    assert result.batch_sizes == [2]
    single = pipeline.process(msgs[2])
    assert_same_features(other.features, single.features)
    assert other.message.header.stamp.nanosec == 2


# ------------------------------------------------------------------------- rig fixture bags

@pytest.mark.parametrize("name,cameras", [("stereo_room", 2), ("rig_room", 4)])
def test_rig_bags_are_small_complete_and_their_ground_truth_is_right(name, cameras):
    """Topics and stamps; calibration with the baseline in P; each camera's pose is the rig's
    composed with its extrinsics; the first frame's pixels are the renderer's at its pose."""
    import cv2
    from bag_helpers import BAGS, read_topic, stamp_ns, topic_counts

    from clidd_ros.render import Pose, quaternion_to_rotation, render, to_uint8
    from clidd_ros.render.scenes import default_camera, room_scene
    from msg_adapters import image_to_numpy

    bag = BAGS / name
    assert sum(f.stat().st_size for f in bag.iterdir()) <= 3 * 1024 * 1024
    frames, rate = fixtures.FIXTURES[name][1:]
    names = [f"cam{k}" for k in range(cameras)]
    expected = {fixtures.RIG_POSE_TOPIC: frames}
    for cam in names:
        expected.update({f"/{cam}/{what}": frames for what in ("image", "camera_info", "pose")})
        expected[f"/{cam}/extrinsics"] = 1
    assert topic_counts(bag) == expected

    def pose_of(msg):
        q, p = msg.pose.orientation, msg.pose.position
        return Pose(quaternion_to_rotation([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z])

    camera, offset = default_camera(), fixtures.RIGS[name][1]
    rigs = [pose_of(msg) for _, msg in read_topic(bag, fixtures.RIG_POSE_TOPIC)]
    for j, cam in enumerate(names):
        (_, extrinsic), = read_topic(bag, f"/{cam}/extrinsics")
        assert extrinsic.header.frame_id == fixtures.RIG_FRAME
        images = read_topic(bag, f"/{cam}/image")
        infos = read_topic(bag, f"/{cam}/camera_info")
        poses = [pose_of(msg) for _, msg in read_topic(bag, f"/{cam}/pose")]
        for k, ((t, image), (_, info)) in enumerate(zip(images, infos, strict=True)):
            assert t == stamp_ns(image.header) == stamp_ns(info.header) == \
                fixtures.START_NS + round(k * 1e9 / rate) + j * offset
            assert image.header.frame_id == f"{cam}_optical"
            tx = info.p.reshape(3, 4)[0, 3]
            right = cam in ("cam1", "cam3")
            np.testing.assert_allclose(tx, -camera.fx * 0.12 if right else 0.0, atol=1e-9)
        if offset == 0:  # a camera exposed with the rig: its pose is rig o extrinsics
            rig_from_cam = pose_of(extrinsic)
            for rig, pose in zip(rigs, poses, strict=True):
                np.testing.assert_allclose(pose.rotation, rig.rotation @ rig_from_cam.rotation,
                                           atol=1e-9)
                np.testing.assert_allclose(
                    pose.position, rig.position + rig.rotation @ rig_from_cam.position,
                    atol=1e-9)
        rgb = to_uint8(render(room_scene(), camera, poses[0], fixtures.SUPERSAMPLE)[0])
        diff = np.abs(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(int)
                      - image_to_numpy(images[0][1]).astype(int))
        assert diff.max() <= 1 and diff.mean() < 0.01
