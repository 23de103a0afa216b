"""`clidd-bag process` offline: structure, stamps, matches, interop, and (shipped A48 weights)
match accuracy against the planar_flight ground truth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bag_helpers import BAGS, FIXTURE_BAGS, TYPESTORE, read_topic, stamp_ns, topic_counts
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from clidd_ros.bagio.messages import matrix_from_message
from clidd_ros.bagtools import fixtures
from clidd_ros.model.weights import load_manifest
from clidd_ros.render import apply_homography
from clidd_ros.tools.bag_cli import main
from msg_adapters import pointcloud2_to_features, pointcloud2_to_matches

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
# Light settings for structure tests: random weights, small network input, MNN matching so
# that random descriptors still give matches to check.
FAST = ["--weights", "random", "--device", "cpu", "--max-keypoints", "256",
        "--max-image-size", "160", "--method", "mnn", "--threshold", "0", "--no-progress"]


def shipped_a48_available() -> bool:
    return "A48" in load_manifest().get("variants", {})


def image_topics(bag: Path) -> list[str]:
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        return sorted({c.topic for c in reader.connections if c.msgtype in IMAGE_TYPES})


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """Every committed bag processed once (all image topics), shared by the tests below."""
    out = {}
    for name in FIXTURE_BAGS:
        target = tmp_path_factory.mktemp("processed") / name
        assert main(["process", str(BAGS / name), str(target), *FAST]) == 0
        out[name] = target
    return out


@pytest.mark.parametrize("name", FIXTURE_BAGS)
def test_one_features_message_per_image_with_its_stamp(processed, name):
    source, output = BAGS / name, processed[name]
    topics = image_topics(source)
    assert len(topics) >= 2
    for topic in topics:
        images = read_topic(source, topic)
        features = read_topic(output, f"{topic}/features")
        assert len(features) == len(images)
        for (t_img, img), (t_feat, feat) in zip(images, features):
            assert t_feat == t_img and stamp_ns(feat.header) == stamp_ns(img.header)
            assert feat.header.frame_id == img.header.frame_id
            decoded = pointcloud2_to_features(feat)
            assert 0 < len(decoded.keypoints) <= 256
            assert decoded.variant == "A48" and decoded.descriptors.shape[1] == 48
            assert (decoded.keypoints >= -0.5).all()  # fixture images are all 320x240
            assert (decoded.keypoints[:, 0] <= 319.5).all()
            assert (decoded.keypoints[:, 1] <= 239.5).all()


@pytest.mark.parametrize("name", FIXTURE_BAGS)
def test_matches_pair_consecutive_frames_and_index_the_features(processed, name):
    output = processed[name]
    for topic in image_topics(BAGS / name):
        features = [pointcloud2_to_features(m) for _, m in read_topic(output,
                                                                       f"{topic}/features")]
        matches = read_topic(output, f"{topic}/matches")
        assert len(matches) == len(features) - 1
        total = 0
        for k, (_, msg) in enumerate(matches, start=1):
            decoded = pointcloud2_to_matches(msg)
            assert decoded.stamp1 == features[k].stamp and decoded.stamp0 == features[k - 1].stamp
            i0, i1 = decoded.indices0.astype(int), decoded.indices1.astype(int)
            np.testing.assert_array_equal(decoded.keypoints0, features[k - 1].keypoints[i0])
            np.testing.assert_array_equal(decoded.keypoints1, features[k].keypoints[i1])
            assert len(set(i0)) == len(i0) and len(set(i1)) == len(i1)  # mutual: one-to-one
            total += len(i0)
        assert total > 0


@pytest.mark.parametrize("name", FIXTURE_BAGS)
def test_every_input_message_is_copied_unchanged(processed, name):
    source, output = BAGS / name, processed[name]
    with AnyReader([source], default_typestore=TYPESTORE) as a, \
            AnyReader([output], default_typestore=TYPESTORE) as b:
        original = [(c.topic, t, bytes(raw)) for c, t, raw in a.messages()]
        copied = [(c.topic, t, bytes(raw)) for c, t, raw in b.messages()
                  if c.topic in {x.topic for x in a.connections}]
    assert copied == original
    counts = topic_counts(output)
    assert sum(counts.values()) == len(original) + sum(
        2 * n - 1 for t, n in topic_counts(source).items() if t in image_topics(source))


@pytest.mark.parametrize("name", FIXTURE_BAGS)
def test_output_opens_with_the_mcap_reader_and_decodes_every_message(processed, name):
    mcap_file = processed[name] / f"{name}.mcap"
    with open(mcap_file, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg" and schema.data, schema.name
        decoded = 0
        for schema, channel, _, message in reader.iter_decoded_messages():
            assert channel.message_encoding == "cdr"
            if channel.topic.endswith("/features"):
                assert schema.name == "sensor_msgs/msg/PointCloud2"
                assert message.width > 0 and len(message.data) == message.row_step
            decoded += 1
    assert decoded == summary.statistics.message_count


@pytest.mark.parametrize("name", FIXTURE_BAGS)
def test_output_opens_with_rosbags_and_every_message_deserializes(processed, name):
    with AnyReader([processed[name]]) as reader:  # the bag's own definitions only
        assert all(c.msgdef.data for c in reader.connections)
        for conn, _, raw in reader.messages():
            assert reader.deserialize(raw, conn.msgtype) is not None


@pytest.mark.skipif(not shipped_a48_available(),
                    reason="shipped A48 weights not there yet: clidd_ros/weights/manifest.json "
                    "has no A48 entry")
def test_shipped_a48_matches_follow_the_ground_truth_homographies(tmp_path):
    """>= 90 % of the matches between consecutive planar_flight frames within 3 px."""
    output = tmp_path / "a48"
    assert main(["process", str(BAGS / "planar_flight"), str(output), "--topic",
                 fixtures.MONO_TOPIC, "--device", "cpu", "--no-progress"]) == 0
    to_first = [matrix_from_message(m) for _, m in read_topic(BAGS / "planar_flight",
                                                              fixtures.HOMOGRAPHY_TOPIC)]
    inliers = total = 0
    for k, (_, msg) in enumerate(read_topic(output, f"{fixtures.MONO_TOPIC}/matches"), 1):
        decoded = pointcloud2_to_matches(msg)
        h = np.linalg.inv(to_first[k - 1]) @ to_first[k]  # frame k -> frame k - 1
        error = np.linalg.norm(apply_homography(h, decoded.keypoints1) - decoded.keypoints0,
                               axis=1)
        inliers += int((error < 3.0).sum())
        total += len(error)
    assert total > 0
    print(f"A48 planar_flight: {inliers}/{total} = {inliers / total:.1%} within 3 px")
    assert inliers / total >= 0.90
