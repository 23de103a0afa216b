"""The vo node in this process with real rclpy and DDS: CameraInfo + matches in, Odometry and
PoseStamped out; bad messages are counted failures and the node keeps going. With `stereo:
true`: both CameraInfos, the left:right stereo matches and the left camera's sequential
matches in, metric Odometry out, the counts adding up."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, PointCloud2  # noqa: E402
from test_nodes import wait_for_diagnostics, wait_until  # noqa: E402
from test_stereo_vo import BASELINE, step_matches  # noqa: E402
from test_vo import K, correspondences, motion, with_nan_every_7th_float  # noqa: E402

from clidd_ros.nodes.vo_node import tf_message_class  # noqa: E402
from msg_adapters import matches_to_pointcloud2  # noqa: E402


def header(sec: int):
    from std_msgs.msg import Header

    msg = Header(frame_id="cam_optical")
    msg.stamp.sec = sec
    return msg


def matches(pixels0, pixels1, sec0: int, sec1: int, rows0=None) -> PointCloud2:
    """Matches of frame 0's feature rows ``rows0`` (default 0, 1, ...) to rows 0, 1, ..."""
    count = len(pixels0)
    return matches_to_pointcloud2(np.float32(pixels0), np.float32(pixels1),
                                  np.ones(count, np.float32),
                                  np.arange(count) if rows0 is None else rows0,
                                  np.arange(count), header(sec0), header(sec1))


def camera_info() -> CameraInfo:
    msg = CameraInfo(header=header(0), width=640, height=480, distortion_model="plumb_bob")
    msg.k = K.ravel().tolist()
    msg.d = [0.0] * 5
    return msg


def test_matches_in_odometry_out_and_bad_messages_counted(ros):
    from clidd_ros.nodes.vo_node import make_node

    ros.add(make_node(ros.context, parameter_overrides=[
        Parameter("diagnostics_period", value=0.2), Parameter("scale", value=0.5),
        Parameter("odom_frame_id", value="vo_odom")]))
    odometry = ros.collect(Odometry, "odom")
    poses = ros.collect(PoseStamped, "pose")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    matches_pub = ros.publisher(PointCloud2, "matches")
    info_pub = ros.publisher(CameraInfo, "camera_info")
    ros.wait_for_publisher("odom")

    forward = motion(degrees=0.0, translation=(0.0, 0.0, 0.5))
    pixels0, pixels1, _ = correspondences(forward)
    matches_pub.publish(matches(pixels0, pixels1, 0, 1))  # no camera_info yet: a failure
    wait_for_diagnostics(diagnostics, "vo", lambda v: v.get("failures_no_camera_info") == "1")
    # CameraInfo is best-effort, keep-last 1: publish until the node has it.
    wait_for_diagnostics(diagnostics, "vo", lambda v: info_pub.publish(camera_info()) or
                         v.get("camera_info") == "ok")
    matches_pub.publish(matches(pixels0, pixels1, 1, 2))
    assert wait_until(lambda: odometry and poses), "no Odometry / PoseStamped arrived"
    odom, pose = odometry[-1], poses[-1]
    assert (odom.header.frame_id, odom.child_frame_id) == ("vo_odom", "cam_optical")
    assert (odom.header.stamp.sec, pose.header.frame_id) == (2, "vo_odom")
    # 0.5 m straight ahead along the optical axis = +x in the REP-103 odom frame.
    position = odom.pose.pose.position
    np.testing.assert_allclose([position.x, position.y, position.z], [0.5, 0, 0], atol=0.02)
    assert pose.pose.position.x == pytest.approx(position.x)
    # Honest covariances, never zeros: the unknown monocular scale (100 % of the 0.5 m step)
    # along odom x, the pose's; along the optical axis z, the velocity's (0.5 m/s).
    for covariance, forward in ((odom.pose.covariance, 0), (odom.twist.covariance, 2)):
        covariance = np.asarray(covariance).reshape(6, 6)
        np.testing.assert_allclose(covariance, covariance.T)
        assert np.linalg.eigvalsh(covariance).min() > 0
        assert np.argmax(np.diag(covariance)) == forward
        assert covariance[forward, forward] == pytest.approx(0.25, rel=0.01)

    short = matches(pixels0[:6], pixels1[:6], 2, 3)
    malformed = matches(pixels0, pixels1, 3, 4)
    malformed.fields = [f for f in malformed.fields if f.name != "y0"]
    truncated = matches(pixels0, pixels1, 4, 5)
    truncated.data = truncated.data[:100]
    not_finite = matches(pixels0, pixels1, 5, 6)  # would be a no_model failure, not malformed
    not_finite.data = with_nan_every_7th_float(not_finite.data)
    for msg in (short, malformed, truncated, not_finite):
        matches_pub.publish(msg)
    values = wait_for_diagnostics(diagnostics, "vo", lambda v: v.get("failures") == "5")
    assert values["failures_too_few_matches"] == "1" and values["failures_malformed"] == "3"
    assert values["failures_no_model"] == "0"
    assert values["tracked"] == "1" and values["failed"] == "0"
    matches_pub.publish(matches(pixels0, pixels1, 6, 7))  # still alive: a second step
    assert wait_until(lambda: len(odometry) == 2)
    np.testing.assert_allclose(odometry[-1].pose.pose.position.x, 1.0, atol=0.04)
    values = wait_for_diagnostics(diagnostics, "vo", lambda v: v.get("tracked") == "2")
    assert int(values["inliers"]) > 0.9 * len(pixels0) and float(values["inlier_ratio"]) > 0.9


def test_matches_of_a_second_camera_are_named(ros, capfd):
    """One vo node tracks one camera: matches of another frame_id on its topic are named
    in a warning (they would make one trajectory of both)."""
    from clidd_ros.nodes.vo_node import make_node

    ros.add(make_node(ros.context))
    odometry = ros.collect(Odometry, "odom")
    matches_pub = ros.publisher(PointCloud2, "matches", 10)
    info_pub = ros.publisher(CameraInfo, "camera_info")
    ros.wait_for_publisher("odom")
    pixels0, pixels1, _ = correspondences(motion(degrees=0.0, translation=(0.0, 0.0, 0.5)))
    assert wait_until(lambda: info_pub.publish(camera_info()) or matches_pub.publish(
        matches(pixels0, pixels1, 0, 1)) or odometry)
    other = matches(pixels0, pixels1, 1, 2)
    other.header.frame_id = "rear_optical"
    line = ("/matches: matches of frame_id 'rear_optical' after 'cam_optical': this node "
            "tracks one camera")
    err = []
    assert wait_until(lambda: matches_pub.publish(other) or err.append(capfd.readouterr().err)
                      or line in "".join(err)), "".join(err)


def test_help_needs_no_dds():
    script = Path(sys.executable).parent / "clidd-vo"
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60,
                            env={"PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    assert "nav_msgs/Odometry" in result.stdout and "threshold_px" in result.stdout


def test_process_with_params_file_stops_cleanly_and_refuses_bad_values(ros, tmp_path):
    script = str(Path(sys.executable).parent / "clidd-vo")
    config = str(Path(__file__).resolve().parents[1] / "config" / "vo.yaml")
    log = tmp_path / "vo.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([script, "--ros-args", "--params-file", config, "-p",
                                 "publish_tf:=true"], stdout=out, stderr=subprocess.STDOUT)
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    try:  # diagnostics come from the spinning node: start-up is over
        values = wait_for_diagnostics(diagnostics, "vo", lambda v: "tf" in v)
        assert values["camera_info"] == "none yet"
        tf2 = tf_message_class() is not None
        assert values["tf"] == ("on" if tf2 else "off")
        assert tf2 or "tf2_msgs is not installed: publishing no TF" in log.read_text()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    bad = subprocess.run([script, "--ros-args", "-p", "min_matches:=2"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "min_matches" in bad.stderr, bad.stderr


# ----------------------------------------------------------------------------- stereo

STEREO_STEP = motion(degrees=1.0, translation=(0.01, 0.0, 0.08))  # 8 cm ahead, a little pan


def matches_from(matched, sec0: int, sec1: int) -> PointCloud2:
    """(pixels0, pixels1, rows of frame 0) of :func:`test_stereo_vo.step_matches` as a message."""
    pixels0, pixels1, rows0 = matched
    return matches(pixels0, pixels1, sec0, sec1, rows0)


def stereo_camera_info(tx: float) -> CameraInfo:
    """A rectified camera of a stereo pair: P = [K | (tx, 0, 0)]."""
    msg = camera_info()
    p = np.zeros((3, 4))
    p[:, :3], p[0, 3] = K, tx
    msg.p = p.ravel().tolist()
    return msg


def test_stereo_matches_and_camera_infos_in_metric_odometry_out(ros):
    from clidd_ros.nodes.vo_node import make_node

    node = ros.add(make_node(ros.context, parameter_overrides=[
        Parameter("stereo", value=True), Parameter("left", value="front_left"),
        Parameter("right", value="front_right"), Parameter("diagnostics_period", value=0.2)]))
    odometry = ros.collect(Odometry, "odom")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    sequential_pub = ros.publisher(PointCloud2, "front_left/matches")
    stereo_pub = ros.publisher(PointCloud2, "front_left/front_right/matches")
    left_info = ros.publisher(CameraInfo, "front_left/camera_info")
    right_info = ros.publisher(CameraInfo, "front_right/camera_info")
    ros.wait_for_publisher("odom")

    stereo, sequential = step_matches(STEREO_STEP)
    def calibrated(values) -> bool:  # best-effort, keep-last 1: publish until the node has both
        left_info.publish(stereo_camera_info(0.0))
        right_info.publish(stereo_camera_info(-K[0, 0] * BASELINE))
        return values.get("camera_info") == "ok"

    values = wait_for_diagnostics(diagnostics, "vo", calibrated)
    assert float(values["baseline_m"]) == pytest.approx(BASELINE)
    stereo_pub.publish(matches_from(stereo, 0, 0))
    wait_for_diagnostics(diagnostics, "vo", lambda v: v.get("stereo_received") == "1")
    sequential_pub.publish(matches_from(sequential, 0, 1))
    assert wait_until(lambda: odometry), "no Odometry arrived"
    odom = odometry[-1]
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "cam_optical")
    # Metres: 8 cm along the optical axis = odom +x, 1 cm to the right = odom -y.
    position = odom.pose.pose.position
    np.testing.assert_allclose([position.x, position.y, position.z], [0.08, -0.01, 0.0],
                               atol=0.003)
    # A metric covariance: a few % of the step along it, not the monocular 100 %.
    covariance = np.asarray(odom.pose.covariance).reshape(6, 6)
    assert np.linalg.eigvalsh(covariance).min() > 0
    assert (0.01 * 0.08) ** 2 <= covariance[0, 0] < (0.2 * 0.08) ** 2
    twist = np.asarray(odom.twist.covariance).reshape(6, 6)
    assert odom.twist.twist.linear.z == pytest.approx(0.08, abs=0.003)  # m/s over 1 s
    assert 0 < twist[2, 2] < (0.2 * 0.08) ** 2

    # No stereo matches for frame 1: a counted failure; a malformed stereo message is counted
    # apart (it is no step); frame 2's stereo matches let the next step through.
    sequential_pub.publish(matches_from(sequential, 1, 2))
    broken = matches_from(stereo, 1, 1)
    broken.data = broken.data[:40]
    stereo_pub.publish(broken)
    stereo_pub.publish(matches_from(stereo, 2, 2))
    wait_for_diagnostics(diagnostics, "vo", lambda v: v.get("stereo_received") == "3")
    sequential_pub.publish(matches_from(sequential, 2, 3))
    stereo_pub.publish(matches_from(stereo, 3, 3))  # never used: still waiting at the end
    values = wait_for_diagnostics(diagnostics, "vo", lambda v: v.get("tracked") == "2"
                                  and v.get("stereo_received") == "4")
    assert values["failures"] == "1" and values["failures_no_stereo_matches"] == "1"
    assert values["stereo_malformed"] == "1" and values["stereo_used"] == "2"
    assert int(values["stereo_points"]) == 280 and int(values["inliers"]) >= 270
    np.testing.assert_allclose(odometry[-1].pose.pose.position.x, 0.16, atol=0.006)

    # What run_node does at exit, before the exit line; out of the executor first, so that its
    # spin thread never puts an entity that close() destroys into a wait set.
    ros.executor.remove_node(node)
    time.sleep(0.2)
    node.close()
    counts = node.counted()
    assert counts["received"] == 3 == counts["tracked"] + counts["failures"] + counts["failed"]
    assert counts["dropped"] == 0 and counts["gaps"] == 0
    assert counts["stereo_received"] == 4 == (counts["stereo_used"] + counts["stereo_unused"]
                                              + counts["stereo_malformed"])
    assert counts["stereo_unused"] == 1


def test_stereo_start_up_errors_name_the_parameter(ros_domain_id):
    script = str(Path(sys.executable).parent / "clidd-vo")
    help_text = subprocess.run([script, "--help"], capture_output=True, text=True,
                               timeout=60).stdout
    assert "min_stereo_points" in help_text and "<left>/<right>/matches" in help_text
    for args, message in ((["-p", "right:=cam0"], "two different camera names"),
                          (["-p", "ground_truth_topic:=/gt"], "leave ground_truth_topic empty")):
        bad = subprocess.run([script, "--ros-args", "-p", "stereo:=true", *args],
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and message in bad.stderr, bad.stderr
