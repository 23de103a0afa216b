"""Stereo VO (clidd_ros.stereo_vo): a known rectified rig moved by a known motion gives the
metric motion back; calibrations and stereo matches that cannot give a metric step are counted
failures that name what is wrong; `clidd-eval vo --stereo` on bags/stereo_room."""
from __future__ import annotations

import json

import numpy as np
import pytest
from test_vo import TYPES, K, header, motion

from clidd_ros import stereo_vo
from clidd_ros.evaluation import vo as vo_eval
from clidd_ros.stereo_vo import (
    NO_STEREO_MATCHES,
    NOT_RECTIFIED,
    TOO_FEW_STEREO_POINTS,
    StereoCamera,
    StereoMatchesOdometry,
    estimate_stereo_motion,
    pnp_covariance,
    step_length_error_percent,
)
from clidd_ros.tools import eval_vo
from clidd_ros.vo import (
    BAD_CAMERA_INFO,
    MALFORMED,
    NO_CAMERA_INFO,
    CameraError,
    CameraModel,
    VOSettings,
    direction_error_deg,
    rotation_error_deg,
    rotation_vector,
)
from msg_adapters import matches_to_pointcloud2

BASELINE = 0.12  # K has fx != fy, so that the triangulation's row scaling is exercised


def project(points: np.ndarray, camera_in_left: np.ndarray) -> np.ndarray:
    """Pixels of left-camera points seen by a camera whose pose in the left camera is given."""
    inverse = np.linalg.inv(camera_in_left)
    in_camera = points @ inverse[:3, :3].T + inverse[:3, 3]
    pixels = in_camera @ K.T
    return pixels[:, :2] / pixels[:, 2:]


RIGHT_IN_LEFT = np.eye(4)
RIGHT_IN_LEFT[0, 3] = BASELINE


def camera_infos(baseline=BASELINE, right_k=K, left_tx=0.0, right_ty=0.0):
    """(left, right) CameraInfo of a rectified pair in the ROS stereo convention."""
    def info(k, tx, ty):
        p = np.zeros((3, 4))
        p[:, :3] = k
        p[0, 3], p[1, 3] = tx, ty
        roi = TYPES["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                        width=0, do_rectify=False)
        return TYPES["sensor_msgs/msg/CameraInfo"](
            header=header(0), height=480, width=640, distortion_model="plumb_bob",
            d=np.zeros(5), k=np.asarray(k, float).ravel(), r=np.eye(3).ravel(), p=p.ravel(),
            binning_x=0, binning_y=0, roi=roi)
    return info(K, left_tx, 0.0), info(right_k, -right_k[0, 0] * baseline, right_ty)


def matches_msg(pixels0, pixels1, indices0, sec0: int, sec1: int, frame_id0="left_optical",
                frame_id1="left_optical"):
    count = len(pixels0)
    return matches_to_pointcloud2(
        np.asarray(pixels0, np.float32), np.asarray(pixels1, np.float32),
        np.ones(count, np.float32), np.asarray(indices0), np.arange(count),
        header(sec0, frame_id0), header(sec1, frame_id1),
        msg_cls=TYPES["sensor_msgs/msg/PointCloud2"],
        field_cls=TYPES["sensor_msgs/msg/PointField"])


def scene(count=300, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-3, -2, 2], [3, 2, 10], (count, 3)), rng


def step_matches(step, count=300, noise_px=0.2, seed=0):
    """(stereo, sequential) matches of a scene as (pixels0, pixels1, feature rows of frame 0):
    the left:right pair at frame 0 and the left camera's frame 0 -> 1 after ``step``. The
    rows of frame 0's left features message are shuffled differently in each (they are
    associated by row, not by order); 20 sequential matches have no stereo partner."""
    points, rng = scene(count, seed)
    left0 = project(points, np.eye(4)) + rng.normal(0, noise_px, (count, 2))
    right0 = project(points, RIGHT_IN_LEFT) + rng.normal(0, noise_px, (count, 2))
    left1 = project(points, step) + rng.normal(0, noise_px, (count, 2))
    rows = rng.permutation(count) + 7
    stereo, sequential = rng.permutation(count), rng.permutation(count)[: count - 20]
    return ((left0[stereo], right0[stereo], rows[stereo]),
            (left0[sequential], left1[sequential], rows[sequential]))


def step_messages(step, sec=0, count=300, noise_px=0.2, seed=0, stereo_frame="left_optical"):
    """:func:`step_matches` as the matches messages of frame ``sec`` and ``sec -> sec + 1``."""
    stereo, sequential = step_matches(step, count, noise_px, seed)
    return (matches_msg(*stereo, sec, sec, frame_id0=stereo_frame, frame_id1="right_optical"),
            matches_msg(*sequential, sec, sec + 1))


def tracker(settings=None) -> StereoMatchesOdometry:
    odometry = StereoMatchesOdometry(settings)
    left, right = camera_infos()
    odometry.set_camera_info(left)
    odometry.set_right_camera_info(right)
    return odometry


# ----------------------------------------------------------------------------- geometry

def test_triangulation_inverts_the_projection_and_its_jacobian_is_right():
    points, _ = scene(50)
    rig = StereoCamera.from_camera_infos(*camera_infos())
    assert rig.baseline == pytest.approx(BASELINE)
    left, right = project(points, np.eye(4)), project(points, RIGHT_IN_LEFT)
    triangulated, jacobians = rig.triangulate(left, right)
    np.testing.assert_allclose(triangulated, points, atol=1e-9)
    step = 1e-6
    for column in range(3):  # x_left, y_left, x_right
        moved_left, moved_right = left.copy(), right.copy()
        (moved_right if column == 2 else moved_left)[:, 0 if column != 1 else 1] += step
        numeric = (rig.triangulate(moved_left, moved_right)[0] - triangulated) / step
        np.testing.assert_allclose(jacobians[:, :, column], numeric, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("step", [
    motion(),  # 3 deg about a tilted axis, 0.37 m
    motion(degrees=0.0, translation=(0.0, 0.0, 0.08)),  # straight ahead, 8 cm
    motion(axis=(0, 1, 0), degrees=4.0, translation=(-0.05, 0.01, 0.02)),  # sideways, panning
])
def test_recovers_the_metric_motion_of_a_known_rig(step):
    stereo, sequential = step_messages(step)
    odometry = tracker()
    assert odometry.add_stereo(stereo) == ""
    record = odometry.process(sequential)
    result = record.step
    assert result.ok, (result.reason, result.detail)
    assert (result.matches, result.stereo_points) == (280, 280)
    # Inliers by the plain 1 px reprojection error: on the 0.37 m step (3 baselines) the
    # depth error of near points drops some (measured, 20 seeds: 214 at least; 270 on the
    # others).
    assert result.inliers >= 200
    # Metric: the step's length itself, not only its direction. Measured over 20 seeds at
    # 0.2 px keypoint noise: length error up to 0.8 / 0.8 / 2.2 % (the panning step's
    # 5 cm is the hardest), direction up to 1.0 deg, rotation up to 0.039 deg.
    assert abs(step_length_error_percent(result.motion, step)) < 3.0
    assert direction_error_deg(result.motion[:3, 3], step[:3, 3]) < 1.5
    assert rotation_error_deg(result.motion[:3, :3], step[:3, :3]) < 0.06
    # In the odom frame (REP-103: x forward = the optical axis), in metres.
    np.testing.assert_allclose(record.pose[:3, 3], [step[2, 3], -step[0, 3], -step[1, 3]],
                               atol=0.03 * np.linalg.norm(step[:3, 3]))
    assert odometry.stereo_counts == {"stereo_received": 1, "stereo_used": 1,
                                      "stereo_unused": 0, "stereo_malformed": 0}


def test_chained_steps_give_the_metric_trajectory():
    steps = [motion(axis=(0.2 * k, 1, 0), degrees=1.0 + k, translation=(0.02 * k, 0.0, 0.1))
             for k in range(4)]
    odometry, truth = tracker(), np.eye(4)
    for k, step in enumerate(steps):
        stereo, sequential = step_messages(step, sec=k, seed=k)
        odometry.add_stereo(stereo)
        assert odometry.process(sequential).step.ok, k
        truth = truth @ step
    assert odometry.gaps == 0
    assert rotation_error_deg(odometry.vo.pose[:3, :3], truth[:3, :3]) < 0.1
    error = np.linalg.norm(odometry.vo.pose[:3, 3] - truth[:3, 3])
    assert error < 0.02 * np.linalg.norm(truth[:3, 3]), error


def test_step_covariance_predicts_the_errors_of_the_fit():
    """With the true keypoint noise and no floor, the errors of 40 fits have about the
    predicted spread (normalised squared error per degree of freedom near 1, the point noise
    of the triangulation included); the published covariance (noise = the 1 px inlier threshold,
    MIN_STEP_STD floor) bounds them, and its translation is metric: a few % of the step
    along it, not the monocular 100 %."""
    step, noise_px = motion(degrees=2.0, translation=(0.05, 0.0, 0.1)), 0.3
    settings = VOSettings()
    rig = StereoCamera.from_camera_infos(*camera_infos())
    predicted, published = [], []
    for seed in range(40):
        points, rng = scene(200, seed)
        left0 = project(points, np.eye(4)) + rng.normal(0, noise_px, (200, 2))
        right0 = project(points, RIGHT_IN_LEFT) + rng.normal(0, noise_px, (200, 2))
        left1 = project(points, step) + rng.normal(0, noise_px, (200, 2))
        triangulated, jacobians = rig.triangulate(left0, right0)
        result = estimate_stereo_motion(triangulated, jacobians, left1, rig.camera, settings)
        assert result.ok
        rotation = result.motion[:3, :3].T  # PnP's convention: X1 = R X0 + t
        rvec = rotation_vector(rotation)
        tvec = -rotation @ result.motion[:3, 3]
        with_true_noise = pnp_covariance(rvec, tvec, triangulated, jacobians, K, noise_px,
                                         min_step_std=0.0)
        error = np.concatenate([result.motion[:3, 3] - step[:3, 3],
                                rotation_vector(result.motion[:3, :3] @ step[:3, :3].T)])
        for covariance, out in ((with_true_noise, predicted), (result.covariance, published)):
            assert np.allclose(covariance, covariance.T)
            assert np.linalg.eigvalsh(covariance).min() > 0
            out.append([error[:3] @ np.linalg.solve(covariance[:3, :3], error[:3]) / 3,
                        error[3:] @ np.linalg.solve(covariance[3:, 3:], error[3:]) / 3])
    # Measured 1.62 and 1.40: first order misses the nonlinearity of depth = fx B / d at the
    # far points' 5 px disparities (0.42 px disparity noise: depth biased by ~1 %).
    translation_nees, rotation_nees = np.mean(predicted, axis=0)
    assert 0.6 < translation_nees < 2.0 and 0.6 < rotation_nees < 2.0, np.mean(predicted, 0)
    assert (np.mean(published, axis=0) < 0.5).all()  # conservative
    length = np.linalg.norm(step[:3, 3])
    along = result.motion[:3, 3] / np.linalg.norm(result.motion[:3, 3])
    along_std = np.sqrt(along @ result.covariance[:3, :3] @ along) / length
    assert 0.01 <= along_std < 0.2


# ----------------------------------------------------------------------------- what fails

@pytest.mark.parametrize("infos, message", [
    (camera_infos(baseline=0.0), "P\\[0\\]\\[3\\] = 0: no baseline"),
    (camera_infos(baseline=-0.12), "are left and right swapped"),
    (camera_infos(right_k=K * [[1.01], [1], [1]]), "not a rectified pair"),
    (camera_infos(left_tx=-48.0), "left camera_info has P\\[0\\]\\[3\\] = -48"),
    (camera_infos(right_ty=5.0), "only horizontally rectified pairs"),
    (camera_infos(right_k=np.zeros((3, 3))), "not a rectified pair"),
])
def test_unusable_calibrations_are_refused_with_the_reason(infos, message):
    with pytest.raises(CameraError, match=message):
        StereoCamera.from_camera_infos(*infos)
    odometry = StereoMatchesOdometry()
    odometry.set_camera_info(infos[0])
    odometry.set_right_camera_info(infos[1])
    stereo, sequential = step_messages(motion())
    odometry.add_stereo(stereo)
    result = odometry.process(sequential).step
    assert result.reason == BAD_CAMERA_INFO and odometry.camera_error == result.detail
    assert odometry.camera is None and odometry.vo.failures == {BAD_CAMERA_INFO: 1}


def test_uncalibrated_left_camera_and_missing_camera_infos_are_named():
    zeros = camera_infos(right_k=np.zeros((3, 3)))[1]
    with pytest.raises(CameraError, match="left camera_info P: .*calibrated"):
        StereoCamera.from_camera_infos(zeros, zeros)
    odometry = StereoMatchesOdometry()
    stereo, sequential = step_messages(motion())
    odometry.add_stereo(stereo)
    first = odometry.process(sequential).step
    assert (first.reason, first.detail) == (NO_CAMERA_INFO, "no left and right camera_info yet")
    odometry.set_camera_info(camera_infos()[0])
    stereo, sequential = step_messages(motion(), sec=1)
    odometry.add_stereo(stereo)
    assert odometry.process(sequential).step.detail == "no right camera_info yet"
    odometry.set_right_camera_info(camera_infos()[1])
    stereo, sequential = step_messages(motion(), sec=2)
    odometry.add_stereo(stereo)
    assert odometry.process(sequential).step.ok


def stereo_variant(step, change, sec=0):
    """(stereo, sequential) messages with the stereo matches' pixels changed by ``change``."""
    points, _ = scene()
    left0, right0 = project(points, np.eye(4)), project(points, RIGHT_IN_LEFT)
    sequential = matches_msg(left0, project(points, step), np.arange(len(points)), sec,
                             sec + 1)
    left0, right0 = change(left0, right0)
    return matches_msg(left0, right0, np.arange(len(left0)), sec, sec), sequential


def test_stereo_matches_that_give_no_metric_points_fail_with_the_reason():
    step, odometry = motion(), tracker()
    cases = [
        (lambda left, right: (left[:10], right[:10]), TOO_FEW_STEREO_POINTS, "10 of 10"),
        (lambda left, right: (right, left), TOO_FEW_STEREO_POINTS, "left and right swapped"),
        (lambda left, right: (left, right + [0.0, 6.0]), NOT_RECTIFIED, "rows differ by 6.0"),
        (lambda left, right: (left, right), "", ""),  # the same rig, unchanged: a step
    ]
    for sec, (change, reason, detail) in enumerate(cases):
        stereo, sequential = stereo_variant(step, change, sec)
        pose = odometry.vo.pose.copy()
        odometry.add_stereo(stereo)
        result = odometry.process(sequential).step
        assert result.reason == reason and detail in result.detail, result.detail
        if reason:
            np.testing.assert_array_equal(odometry.vo.pose, pose)  # kept
    assert odometry.vo.failures == {TOO_FEW_STEREO_POINTS: 2, NOT_RECTIFIED: 1}


def test_missing_or_foreign_stereo_matches_and_malformed_ones_are_counted():
    step, odometry = motion(), tracker(VOSettings())
    stereo, sequential = step_messages(step, sec=0)
    assert odometry.process(sequential).step.reason == NO_STEREO_MATCHES  # none for frame 0
    # Stereo matches of another left camera (the rig's rear pair, say) at the same stamp.
    foreign, sequential = step_messages(step, sec=1, stereo_frame="rear_optical")
    odometry.add_stereo(foreign)
    result = odometry.process(sequential).step
    assert result.reason == NO_STEREO_MATCHES and "'rear_optical'" in result.detail
    # The same camera, but the rows point at other keypoints: another features message.
    stereo, sequential = step_messages(step, sec=2, seed=1)
    _, other_sequential = step_messages(step, sec=2, seed=2)
    odometry.add_stereo(stereo)
    result = odometry.process(other_sequential).step
    assert result.reason == NO_STEREO_MATCHES and "different features" in result.detail
    malformed, _ = step_messages(step, sec=3)
    malformed.fields = [f for f in malformed.fields if f.name != "x1"]
    assert "x1" in odometry.add_stereo(malformed)
    truncated, _ = step_messages(step, sec=4)
    truncated.data = truncated.data[:50]
    assert odometry.add_stereo(truncated)
    broken_sequential = step_messages(step, sec=5)[1]
    broken_sequential.data = broken_sequential.data[:50]
    assert odometry.process(broken_sequential).step.reason == MALFORMED
    for sec in range(6, 6 + 35):  # more than STEREO_KEPT wait: the oldest are forgotten
        odometry.add_stereo(step_messages(step, sec=sec)[0])
    assert odometry.drain_stereo() == 30
    counts = odometry.stereo_counts
    assert counts == {"stereo_received": 39, "stereo_used": 2, "stereo_unused": 35,
                      "stereo_malformed": 2}
    assert counts["stereo_received"] == sum(counts[k] for k in ("stereo_used", "stereo_unused",
                                                                "stereo_malformed"))
    assert odometry.vo.failure_count == 4 and odometry.vo.steps == 4


def test_settings_refuse_stereo_values_that_cannot_work():
    assert "min_stereo_points" in VOSettings(min_stereo_points=3).problem()
    assert "max_row_difference_px" in VOSettings(max_row_difference_px=0.0).problem()
    assert "min_disparity_px" in VOSettings(min_disparity_px=-1.0).problem()
    with pytest.raises(ValueError, match="min_stereo_points"):
        StereoMatchesOdometry(VOSettings(min_stereo_points=0))


def test_degenerate_points_are_a_failure_not_a_crash():
    rig = StereoCamera(CameraModel(K), BASELINE)
    points = np.tile([[0.0, 0.0, 5.0]], (30, 1))  # one point, thirty times
    result = estimate_stereo_motion(points, np.zeros((30, 3, 3)), np.tile([[320.0, 240.0]],
                                    (30, 1)), rig.camera, VOSettings())
    assert not result.ok and result.reason in ("no_model", "too_few_inliers")


# ----------------------------------------------------------------------------- evaluation

# Median normalised squared error per degree of freedom of the stereo steps on stereo_room:
# measured 0.048 (translation) and 0.047 (rotation), i.e. published standard deviations about
# 4x the errors; 1 would be exact. Above 1 the covariance claims too much; below the floor it
# says too little to be of use (a covariance inflated 100x gives about 0.0005).
STEREO_ROOM_NEES = (0.01, 1.0)


def _stereo_nees_in_range(row) -> bool:
    low, high = STEREO_ROOM_NEES
    return low < row.translation_nees < high and low < row.rotation_nees < high


def test_stereo_room_metric_scale_with_shipped_a48(monkeypatch):
    """bags/stereo_room through the nodes' objects. Measured (2-core CPU, `clidd-eval vo
    --stereo`): rotation 0.014 deg, direction 0.48 deg, step length 0.57 % (median), 1.58 %
    (p90), no failures; the monocular VO on the same matches 0.041 / 2.45 deg."""
    if not vo_eval.shipped_weights_available("A48"):
        pytest.skip("no shipped A48 weights in clidd_ros/weights/manifest.json yet")
    frames = vo_eval.read_stereo_bag(vo_eval.DEFAULT_STEREO_BAG)
    stereo, mono = vo_eval.evaluate_stereo("A48", frames, VOSettings())
    print("\n".join(vo_eval.format_table([stereo, mono])))
    assert stereo.pairs == mono.pairs == len(frames.left) - 1
    assert stereo.failures == 0, stereo.failure_reasons
    assert stereo.scale_median < 1.0 and stereo.scale_p90 < 3.0
    assert stereo.rotation_median < 0.05 and stereo.direction_median < 1.5
    assert stereo.direction_median < mono.direction_median
    assert _stereo_nees_in_range(stereo), (stereo.translation_nees, stereo.rotation_nees)
    # The check tells a useful covariance from one that says nothing: inflated 100x, it fails.
    real_covariance = stereo_vo.pnp_covariance
    monkeypatch.setattr(stereo_vo, "pnp_covariance",
                        lambda *args, **kwargs: 100 * real_covariance(*args, **kwargs))
    inflated, _ = vo_eval.evaluate_stereo("A48", frames, VOSettings())
    assert inflated.failures == 0
    assert not _stereo_nees_in_range(inflated), (inflated.translation_nees,
                                                 inflated.rotation_nees)


def test_cli_stereo_writes_table_json_and_plot_and_refuses_orb(tmp_path, capsys):
    code = eval_vo.main(["--stereo", "--weights", "random", "--max-frames", "3",
                         "--out", str(tmp_path)])
    assert code == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "stereo_room" in out and "len% med" in out
    assert "vo: 100%" in captured.err and "3/3" in captured.err  # progress, on stderr
    rows = json.loads((tmp_path / "results.json").read_text())
    assert [(r["method"], r["pairs"], r["metric"]) for r in rows] == [
        ("CLIDD-A48 stereo", 2, True), ("CLIDD-A48 mono", 2, False)]
    for row in rows:  # random descriptors: whatever failed is counted by its reason
        assert sum(row["failure_reasons"].values()) == row["failures"] <= 2
    assert (tmp_path / "stereo_room_stereo_trajectory.png").stat().st_size > 10_000
    assert eval_vo.main(["--stereo", "--methods", "ORB", "--out", str(tmp_path)]) == 2
    assert "'ORB' is not a CLIDD variant" in capsys.readouterr().err
    assert eval_vo.main(["--stereo", "--right", "cam7", "--out", str(tmp_path)]) == 2
    assert "no /cam7/camera_info, /cam7/image" in capsys.readouterr().err
