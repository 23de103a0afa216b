"""Real sequences from ../shared (KITTI, TUM): image folder -> bag with `clidd-bag record`
into a temporary folder (never committed) -> `clidd-bag process` with the shipped A48; every
frame must be processed, and the inlier ratio of the matches under essential-matrix RANSAC
with the given intrinsics must reach a floor. Skipped when ../shared is absent."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from bag_helpers import read_topic

from clidd_ros.bagio.messages import load_intrinsics
from clidd_ros.tools.bag_cli import main
from msg_adapters import pointcloud2_to_matches

pytestmark = [pytest.mark.shared, pytest.mark.slow]
SEQUENCES = {"kitti_000100": "rate", "tum_fr2_desk": "filenames"}
# Shipped A48, dual-softmax, 512 keypoints: measured 70.8 % (KITTI) and 71.2 % (TUM); the
# floor leaves ten points of margin for other CPUs' rounding and RANSAC's draws.
INLIER_RATIO_FLOOR = 0.60
TOPIC = "/camera/image_raw"


def inlier_ratio(matches, intrinsics) -> tuple[int, int]:
    """(inliers, matches) summed over frame pairs, RANSAC on undistorted normalised points
    with a 1 px threshold."""
    k = intrinsics.K
    dist = np.asarray(intrinsics.distortion or [0.0] * 5)
    inliers = total = 0
    for _, msg in matches:
        decoded = pointcloud2_to_matches(msg)
        if len(decoded.keypoints0) < 8:
            total += len(decoded.keypoints0)
            continue
        p0, p1 = (cv2.undistortPoints(p.reshape(-1, 1, 2).astype(np.float64), k, dist)
                  for p in (decoded.keypoints0, decoded.keypoints1))
        _, mask = cv2.findEssentialMat(p0, p1, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                       threshold=1.0 / intrinsics.fx)
        inliers += int(mask.sum()) if mask is not None else 0
        total += len(decoded.keypoints0)
    return inliers, total


@pytest.mark.parametrize("name", sorted(SEQUENCES))
def test_real_sequence_bag_is_fully_processed(shared_dir, tmp_path, name, record_property):
    folder = shared_dir / "data" / "sequences" / name
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    intrinsics_file = folder / "intrinsics.yaml"
    frames = sorted(folder.glob("*.png"))
    bag, output = tmp_path / f"{name}_bag", tmp_path / f"{name}_processed"
    assert main(["record", str(bag), "--images", str(folder), "--camera-info",
                 str(intrinsics_file), "--stamps", SEQUENCES[name], "--start-time",
                 "1000"]) == 0
    images = read_topic(bag, TOPIC)
    assert len(images) == len(frames) and len(read_topic(bag, "/camera/camera_info")) == \
        len(frames)
    assert main(["process", str(bag), str(output), "--device", "cpu", "--max-keypoints",
                 "512", "--no-progress"]) == 0
    features = read_topic(output, f"{TOPIC}/features")
    assert [m.header.stamp for _, m in features] == [m.header.stamp for _, m in images]
    matches = read_topic(output, f"{TOPIC}/matches")
    assert len(matches) == len(frames) - 1
    inliers, total = inlier_ratio(matches, load_intrinsics(intrinsics_file))
    assert total > 0
    ratio = inliers / total
    record_property(f"{name}_inlier_ratio", ratio)
    print(f"{name} (shipped A48, dual_softmax): {len(features)} frames, {total} matches, "
          f"essential-matrix RANSAC inlier ratio {ratio:.1%}")
    assert ratio >= INLIER_RATIO_FLOOR, f"{name}: inlier ratio {ratio:.1%}"
