"""The ROS-free VO front end (clidd_ros.vo) on synthetic correspondences with known motion."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from clidd_ros.render import quaternion_to_rotation, rotation_about
from clidd_ros.vo import (
    BAD_CAMERA_INFO,
    MALFORMED,
    MIN_DIRECTION_STD,
    NO_CAMERA_INFO,
    NO_MODEL,
    SCALE_STD,
    TOO_FEW_MATCHES,
    UNOBSERVED_VARIANCE,
    CameraError,
    CameraModel,
    GroundTruthScale,
    VisualOdometry,
    VOSettings,
    direction_error_deg,
    make_pose,
    motion_covariance,
    odometry_message,
    odometry_records,
    rotation_error_deg,
    rotation_vector,
    transform_message,
)
from msg_adapters import matches_to_pointcloud2

TYPES = get_typestore(Stores.ROS2_JAZZY).types
K = np.array([[400.0, 0.0, 320.0], [0.0, 410.0, 240.0], [0.0, 0.0, 1.0]])
TUM_DISTORTION = np.array([0.2312, -0.7849, -0.0033, -0.0001, 0.9172])


def motion(axis=(0.1, 1.0, 0.05), degrees=3.0, translation=(0.3, 0.05, 0.2)) -> np.ndarray:
    """Pose of camera 1 in camera 0 (X0 = R X1 + t)."""
    return make_pose(rotation_about(axis, np.radians(degrees)), translation)


def project(points_cam0: np.ndarray, pose: np.ndarray, distortion=None) -> np.ndarray:
    """Pixels of camera-0 points seen from the camera at ``pose`` (in camera 0)."""
    inverse = np.linalg.inv(pose)
    rvec = cv2.Rodrigues(inverse[:3, :3])[0]
    pixels, _ = cv2.projectPoints(points_cam0, rvec, inverse[:3, 3], K,
                                  np.zeros(5) if distortion is None else distortion)
    return pixels.reshape(-1, 2)


def correspondences(step: np.ndarray, count=400, noise_px=0.3, outliers=0.0, seed=0,
                    distortion=None):
    rng = np.random.default_rng(seed)
    points = rng.uniform([-3, -2, 4], [3, 2, 12], (count, 3))
    pixels0 = project(points, np.eye(4), distortion) + rng.normal(0, noise_px, (count, 2))
    pixels1 = project(points, step, distortion) + rng.normal(0, noise_px, (count, 2))
    bad = rng.random(count) < outliers
    pixels1[bad] = rng.uniform([0, 0], [640, 480], (int(bad.sum()), 2))
    return pixels0, pixels1, bad


def with_nan_every_7th_float(data) -> bytes:
    """A PointCloud2's ``data`` with every 7th float32 NaN (keypoints, scores, descriptors or
    match coordinates, depending on the layout)."""
    floats = np.frombuffer(bytes(data), np.float32).copy()
    floats[::7] = np.nan
    return floats.tobytes()


def errors(result, truth) -> tuple[float, float]:
    return (rotation_error_deg(result.motion[:3, :3], truth[:3, :3]),
            direction_error_deg(result.motion[:3, 3], truth[:3, 3]))


@pytest.mark.parametrize("step", [
    motion(),
    motion(degrees=0.0, translation=(0.0, 0.0, 0.5)),  # straight ahead
    motion(axis=(0, 0, 1), degrees=5.0, translation=(-0.4, 0.1, 0.0)),  # sideways, rolling
])
def test_recovers_known_motion(step):
    vo = VisualOdometry()
    pixels0, pixels1, _ = correspondences(step)
    result = vo.step(pixels0, pixels1, CameraModel(K))
    assert result.ok and vo.failure_count == 0
    rotation_error, direction_error = errors(result, step)
    assert rotation_error < 0.1
    assert direction_error < 2.0
    assert np.linalg.norm(result.motion[:3, 3]) == pytest.approx(1.0)  # unit norm by default
    assert result.inliers >= 0.9 * len(pixels0)


def test_outliers_are_rejected():
    step = motion()
    pixels0, pixels1, bad = correspondences(step, count=600, outliers=0.4, seed=3)
    result = VisualOdometry().step(pixels0, pixels1, CameraModel(K))
    rotation_error, direction_error = errors(result, step)
    assert rotation_error < 0.15 and direction_error < 3.0
    good = int((~bad).sum())
    assert 0.85 * good <= result.inliers <= good + 0.02 * len(bad)
    assert result.inlier_ratio == pytest.approx(result.inliers / 600)


def test_too_few_matches_is_a_counted_failure_that_keeps_the_pose():
    vo = VisualOdometry(VOSettings(min_matches=20))
    camera = CameraModel(K)
    pixels0, pixels1, _ = correspondences(motion())
    assert vo.step(pixels0, pixels1, camera).ok
    pose = vo.pose.copy()
    result = vo.step(pixels0[:12], pixels1[:12], camera)
    assert not result.ok and result.reason == TOO_FEW_MATCHES and result.matches == 12
    empty = vo.step(np.zeros((0, 2)), np.zeros((0, 2)), camera)
    assert empty.reason == TOO_FEW_MATCHES
    nan = pixels1.copy()
    nan[0] = np.nan
    assert vo.step(pixels0, nan, camera).reason == NO_MODEL
    np.testing.assert_array_equal(vo.pose, pose)
    assert vo.failures == {TOO_FEW_MATCHES: 2, NO_MODEL: 1} and vo.steps == 4


def test_chained_trajectory_with_given_scale():
    """Five steps with ground-truth lengths: the chained pose is the true final pose."""
    steps = [motion(axis=(0.2 * k, 1, 0), degrees=2.0 + k, translation=(0.1 * k, 0.0, 0.4))
             for k in range(5)]
    vo, truth = VisualOdometry(), np.eye(4)
    rng = np.random.default_rng(5)
    camera = CameraModel(K)
    for k, step in enumerate(steps):
        points_cam0 = rng.uniform([-4, -3, 5], [4, 3, 14], (400, 3))  # in this step's camera 0
        pixels0 = project(points_cam0, np.eye(4)) + rng.normal(0, 0.2, (400, 2))
        pixels1 = project(points_cam0, step) + rng.normal(0, 0.2, (400, 2))
        assert vo.step(pixels0, pixels1, camera, scale=np.linalg.norm(step[:3, 3])).ok, k
        truth = truth @ step
    assert rotation_error_deg(vo.pose[:3, :3], truth[:3, :3]) < 0.3
    assert np.linalg.norm(vo.pose[:3, 3] - truth[:3, 3]) < 0.05 * np.linalg.norm(truth[:3, 3])


def test_distortion_is_undone():
    step = motion()
    pixels0, pixels1, _ = correspondences(step, distortion=TUM_DISTORTION, noise_px=0.2, seed=1)
    distorted = CameraModel(K, TUM_DISTORTION, "plumb_bob")
    rotation_error, direction_error = errors(VisualOdometry().step(pixels0, pixels1, distorted),
                                             step)
    assert rotation_error < 0.1 and direction_error < 2.0
    ignored = VisualOdometry().step(pixels0, pixels1, CameraModel(K))
    assert not ignored.ok or max(errors(ignored, step)) > 3 * max(rotation_error,
                                                                  direction_error)


@pytest.mark.parametrize("model, coefficients, project_points", [
    ("plumb_bob", TUM_DISTORTION, cv2.projectPoints),
    ("rational_polynomial", np.array([0.1, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.005]),
     cv2.projectPoints),
    ("equidistant", np.array([0.05, -0.01, 0.002, -0.0005]), cv2.fisheye.projectPoints),
])
def test_normalise_inverts_the_projection(model, coefficients, project_points):
    rng = np.random.default_rng(2)
    normalised = rng.uniform(-0.6, 0.6, (200, 2))
    points = np.concatenate([normalised, np.ones((200, 1))], axis=1).reshape(-1, 1, 3)
    pixels, _ = project_points(points, np.zeros(3), np.zeros(3), K, coefficients)
    recovered = CameraModel(K, coefficients, model).normalise(pixels.reshape(-1, 2))
    np.testing.assert_allclose(recovered, normalised, atol=1e-6)


def test_camera_model_errors_are_clear():
    with pytest.raises(CameraError, match="calibrated"):
        CameraModel(np.zeros((3, 3)))
    with pytest.raises(CameraError, match="not supported"):
        CameraModel(K, [0.1, 0, 0, 0], "kannala")
    assert CameraModel(K, np.zeros(5), "").distortion.size == 0  # zeros: no distortion
    with pytest.raises(ValueError, match="min_matches"):
        VisualOdometry(VOSettings(min_matches=3))


# ----------------------------------------------------------------------------- messages

def header(sec: int, frame_id: str = "camera_optical"):
    return TYPES["std_msgs/msg/Header"](
        stamp=TYPES["builtin_interfaces/msg/Time"](sec=sec, nanosec=0), frame_id=frame_id)


def matches_msg(pixels0, pixels1, sec0: int, sec1: int):
    count = len(pixels0)
    return matches_to_pointcloud2(
        np.asarray(pixels0, np.float32), np.asarray(pixels1, np.float32),
        np.ones(count, np.float32), np.arange(count), np.arange(count), header(sec0),
        header(sec1), msg_cls=TYPES["sensor_msgs/msg/PointCloud2"],
        field_cls=TYPES["sensor_msgs/msg/PointField"])


def camera_info(k=K, d=(), model="plumb_bob"):
    p = np.zeros((3, 4))
    p[:, :3] = k
    roi = TYPES["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
    return TYPES["sensor_msgs/msg/CameraInfo"](
        header=header(0), height=480, width=640, distortion_model=model,
        d=np.asarray(d, float), k=np.asarray(k, float).ravel(), r=np.eye(3).ravel(),
        p=p.ravel(), binning_x=0, binning_y=0, roi=roi)


def test_offline_twin_records_failures_gaps_and_odom_axes():
    forward = motion(degrees=0.0, translation=(0.0, 0.0, 0.5))
    pixels0, pixels1, _ = correspondences(forward)
    malformed = matches_msg(pixels0, pixels1, 3, 4)
    malformed.fields = [f for f in malformed.fields if f.name != "x1"]
    truth = GroundTruthScale()
    for sec, position in ((1, (0, 0, 0)), (2, (0, 0, 0.5)), (5, (0, 0, 0.75))):
        truth.add((sec, 0), position)
    records = list(odometry_records([
        (matches_msg(pixels0, pixels1, 0, 1), None),  # no calibration yet
        (matches_msg(pixels0, pixels1, 1, 2), camera_info()),
        (malformed, None),
        (matches_msg(pixels0[:5], pixels1[:5], 4, 5), None),  # gap: frame 2 -> 4 missing
        (matches_msg(pixels0, pixels1, 5, 6), camera_info(np.zeros((3, 3)))),
    ], ground_truth=truth))
    assert [r.step.reason for r in records] == [NO_CAMERA_INFO, "", MALFORMED,
                                               TOO_FEW_MATCHES, BAD_CAMERA_INFO]
    assert [r.gap for r in records] == [False, False, False, True, False]
    assert records[1].step.ok and records[1].dt == pytest.approx(1.0)
    # Forward along the optical axis is +x in the REP-103 odom frame; 0.5 m from the truth.
    np.testing.assert_allclose(records[1].pose[:3, 3], [0.5, 0, 0], atol=0.02)
    for later in records[2:]:  # failures keep the pose
        np.testing.assert_array_equal(later.pose, records[1].pose)
    odom = odometry_message(records[1], TYPES["nav_msgs/msg/Odometry"], "odom", "cam")
    assert (odom.header.frame_id, odom.child_frame_id, odom.header.stamp.sec) == ("odom", "cam", 2)
    assert odom.pose.pose.position.x == pytest.approx(0.5, abs=0.02)
    # The camera's optical axis (z) points along odom x, its x axis (right) along odom -y.
    q = odom.pose.pose.orientation
    rotation = quaternion_to_rotation([q.x, q.y, q.z, q.w])
    np.testing.assert_allclose(rotation[:, 2], [1, 0, 0], atol=0.01)
    np.testing.assert_allclose(rotation[:, 0], [0, -1, 0], atol=0.01)
    assert odom.twist.twist.linear.z == pytest.approx(0.5, abs=0.02)  # 0.5 m in 1 s, camera z
    tf = transform_message(records[1], TYPES["tf2_msgs/msg/TFMessage"], "odom", "cam")
    (transform,) = tf.transforms
    assert (transform.header.frame_id, transform.child_frame_id) == ("odom", "cam")
    assert transform.transform.translation.x == odom.pose.pose.position.x
    assert transform.transform.rotation == odom.pose.pose.orientation


def test_config_file_lists_every_node_parameter_with_its_default():
    import yaml

    from clidd_ros.nodes.vo_node import PARAMS

    config = yaml.safe_load((Path(__file__).resolve().parents[1] / "config/vo.yaml").read_text())
    values = config["/**"]["ros__parameters"]
    assert values == {p.name: p.default for p in PARAMS}
    assert VOSettings().updated(values) == VOSettings()  # the node's defaults are the core's


def test_camera_info_rectified_uses_p_and_ignores_distortion():
    info = camera_info(d=TUM_DISTORTION)
    rectified_k = np.array([[380.0, 0, 300.0], [0, 380.0, 230.0], [0, 0, 1]])
    info.p = np.concatenate([rectified_k, np.zeros((3, 1))], axis=1).ravel()
    raw = CameraModel.from_camera_info(info)
    np.testing.assert_array_equal(raw.K, K)
    np.testing.assert_array_equal(raw.distortion, TUM_DISTORTION)
    rectified = CameraModel.from_camera_info(info, rectified=True)
    np.testing.assert_array_equal(rectified.K, rectified_k)
    assert rectified.distortion.size == 0


# ----------------------------------------------------------------------------- covariance

def test_step_covariance_predicts_the_errors_of_the_fit():
    """The first-order machinery (Sampson Jacobian, its mapping to the motion) is right: with
    the true noise and no direction floor, the errors of 40 fits have the predicted spread
    (chi-square per degree of freedom near 1); the published covariance, with the noise taken
    as the inlier threshold (1 px here, 3x the noise) and the floor, bounds them."""
    step, camera, noise_px = motion(), CameraModel(K), 0.3
    direction_true = step[:3, 3] / np.linalg.norm(step[:3, 3])
    predicted, published = [], []
    for seed in range(40):
        pixels0, pixels1, _ = correspondences(step, noise_px=noise_px, seed=seed)
        result = VisualOdometry().step(pixels0, pixels1, camera)
        rotation = result.motion[:3, :3].T  # recoverPose's convention: X1 = R X0 + t
        translation = -rotation @ result.motion[:3, 3]
        with_true_noise = motion_covariance(
            rotation, translation, 1.0, camera.normalise(pixels0), camera.normalise(pixels1),
            noise_px / camera.focal, min_direction_std=0.0)
        phi = rotation_vector(result.motion[:3, :3] @ step[:3, :3].T)
        # The direction error in the plane across the estimated translation.
        across = np.linalg.svd(result.motion[None, :3, 3])[2][1:]
        error = across @ (result.motion[:3, 3] - direction_true)
        for covariance, out in ((with_true_noise, predicted), (result.covariance, published)):
            assert np.allclose(covariance, covariance.T)
            assert np.linalg.eigvalsh(covariance).min() > 0
            out.append((phi @ np.linalg.solve(covariance[3:, 3:], phi) / 3,
                        error @ np.linalg.solve(across @ covariance[:3, :3] @ across.T,
                                                error) / 2))
    rotation_chi2, direction_chi2 = np.mean(predicted, axis=0)
    assert 0.5 < rotation_chi2 < 2.0 and 0.5 < direction_chi2 < 2.0, (rotation_chi2,
                                                                      direction_chi2)
    assert (np.mean(published, axis=0) < 0.5).all()  # conservative
    # Along the translation the length is unknown (monocular): SCALE_STD of it, dominating.
    along = result.motion[:3, 3] @ result.covariance[:3, :3] @ result.motion[:3, 3]
    assert along == pytest.approx(SCALE_STD ** 2, rel=1e-3)
    across_std = np.sqrt(np.linalg.eigvalsh(result.covariance[:3, :3])[:2])
    assert (across_std >= MIN_DIRECTION_STD * 0.999).all()


def test_chained_covariance_grows_in_odom_axes_and_scale_zero_leaves_position_open():
    forward = motion(degrees=0.0, translation=(0.0, 0.0, 0.5))
    pixels0, pixels1, _ = correspondences(forward)
    records = list(odometry_records([(matches_msg(pixels0, pixels1, k, k + 1), camera_info())
                                     for k in range(3)], VOSettings(scale=0.5)))
    assert all(r.step.ok for r in records)
    traces = [np.trace(r.covariance[:3, :3]) for r in records]
    assert traces[0] > 0 and traces[0] < traces[1] < traces[2]
    first = records[0].covariance
    # Forward is odom +x: the unknown length lies along x, 100 % of the 0.5 m step.
    assert np.argmax(np.diag(first)[:3]) == 0
    assert first[0, 0] == pytest.approx((SCALE_STD * 0.5) ** 2, rel=0.01)
    assert (np.diag(first)[3:] > 0).all()
    # The twist (camera frame): 0.5 m/s along the optical axis, known to SCALE_STD.
    twist = records[0].twist_covariance
    assert np.argmax(np.diag(twist)[:3]) == 2 and twist[2, 2] == pytest.approx(0.25, rel=0.01)
    assert np.linalg.eigvalsh(twist).min() > 0
    odom = odometry_message(records[2], TYPES["nav_msgs/msg/Odometry"], "odom", "cam")
    np.testing.assert_allclose(np.asarray(odom.pose.covariance).reshape(6, 6),
                               records[2].covariance)
    np.testing.assert_allclose(np.asarray(odom.twist.covariance).reshape(6, 6),
                               records[2].twist_covariance)

    orientation_only = list(odometry_records([(matches_msg(pixels0, pixels1, 0, 1),
                                               camera_info())], VOSettings(scale=0.0)))[0]
    assert orientation_only.step.ok
    np.testing.assert_allclose(np.diag(orientation_only.covariance)[:3], UNOBSERVED_VARIANCE)
    assert (np.diag(orientation_only.covariance)[3:] < 1e-3).all()


def test_non_finite_match_coordinates_are_malformed():
    pixels0, pixels1, _ = correspondences(motion())
    poisoned = matches_msg(pixels0, pixels1, 0, 1)
    poisoned.data = with_nan_every_7th_float(poisoned.data)
    (record,) = odometry_records([(poisoned, camera_info())])
    assert record.step.reason == MALFORMED and "keypoints0" in record.step.detail
    assert "NaN" in record.step.detail
