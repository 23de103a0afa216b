"""clidd vo node: matches PointCloud2 + CameraInfo -> nav_msgs/Odometry and PoseStamped.

Thin rclpy glue over :class:`clidd_ros.vo.MatchesOdometry` (the same object that
``clidd-bag process --vo`` runs), or with ``stereo: true`` over
:class:`clidd_ros.stereo_vo.StereoMatchesOdometry`: the left camera's sequential matches plus
the left:right stereo matches of a rectified pair (the matcher's rig topics) and both
CameraInfos give metric steps. Every (sequential) matches message is processed in arrival
order in the subscription callback (a chained trajectory cannot skip a step, so nothing is
dropped on purpose); a message that cannot give a pose (too few matches or inliers, no
calibration, no usable stereo matches, or malformed: undecodable, or non-finite coordinates)
is a counted failure and the pose stays put, so at exit received = tracked + failures + failed,
and in stereo mode stereo_received = stereo_used + stereo_unused + stereo_malformed. Odometry
carries the covariance of the pose and of the twist (:mod:`clidd_ros.vo`, docs/vo.md).
TF (odom -> camera) is published only when tf2_msgs is installed.
"""
from __future__ import annotations

import time
from dataclasses import replace

from ..stereo_vo import STEREO_FAILURE_REASONS, StereoMatchesOdometry
from ..vo import (
    FAILURE_REASONS,
    GroundTruthScale,
    MatchesOdometry,
    VOSettings,
    odometry_message,
    pose_stamped_message,
    transform_message,
)
from .body import NodeBody, StartupError, build_node
from .diagnostics import Diagnostics, Health
from .params import DIAGNOSTICS_PARAMS, MANAGED_PARAMS, QOS_PARAMS, Param, check_params, usage
from .run import run_node
from .transport import logged_matches, qos_profile

NODE_NAME = "clidd_vo"
SUMMARY = ("Monocular visual odometry from CLIDD matches: essential matrix (USAC_MAGSAC) and "
           "recoverPose per frame pair, chained into odom -> camera. Translation is unit-norm "
           "per step (monocular scale is unknown) unless `scale` or `ground_truth_topic` says. "
           "With `stereo: true`: metric steps from a rectified stereo pair (PnP on the "
           "triangulated stereo matches).")
TOPICS = (
    "sub  matches              sensor_msgs/PointCloud2      (msg_adapters layout)",
    "sub  camera_info          sensor_msgs/CameraInfo       (K, D of the matched image)",
    "sub  <ground_truth_topic> geometry_msgs/PoseStamped    (only when set: step lengths)",
    "sub  <left>/matches       sensor_msgs/PointCloud2      (stereo: left sequential matches)",
    "sub  <left>/<right>/matches sensor_msgs/PointCloud2    (stereo: left:right matches)",
    "sub  <left>/camera_info, <right>/camera_info  sensor_msgs/CameraInfo  (stereo: P, "
    "baseline in the right one's)",
    "pub  odom                 nav_msgs/Odometry            (odom_frame_id -> camera frame)",
    "pub  pose                 geometry_msgs/PoseStamped    (camera in odom_frame_id)",
    "pub  /tf                  tf2_msgs/TFMessage           (publish_tf, if tf2_msgs exists)",
    "pub  /diagnostics         diagnostic_msgs/DiagnosticArray",
)

# A chained trajectory must not lose steps: matches are subscribed reliable, keep last 10.
_QOS = {"qos_depth": (10, "Subscription history depth of `matches` (keep last N)."),
        "qos_reliability": ("reliable", None)}
PARAMS = (
    Param("odom_frame_id", "odom", "Fixed frame of the trajectory: the first camera's position "
          "with REP-103 axes (x forward, y left, z up).", read_only=True),
    Param("child_frame_id", "", "Frame whose pose is published; empty = the matches' "
          "header frame_id (the camera optical frame).", read_only=True),
    Param("publish_tf", True, "Also broadcast odom -> child on /tf (needs tf2_msgs; "
          "without it the node logs that and publishes no TF).", read_only=True),
    Param("rectified", False, "The matches come from rectified images: use CameraInfo P "
          "(left 3x3) and no distortion instead of K and D.", read_only=True),
    Param("min_matches", 20, "Fewer matches than this: the step fails (pose kept).",
          int_range=(5, 100000)),
    Param("min_inliers", 15, "Fewer essential-matrix inliers passing the cheirality check: "
          "the step fails (pose kept).", int_range=(5, 100000)),
    Param("threshold_px", 1.0, "USAC_MAGSAC inlier threshold in pixels (also the Sampson "
          "distance that selects the inliers the pose is refined on).",
          float_range=(0.01, 100.0)),
    Param("confidence", 0.999, "USAC_MAGSAC confidence.", float_range=(0.5, 0.999999)),
    Param("max_iterations", 1000, "USAC_MAGSAC iterations at most.", int_range=(1, 1000000)),
    Param("scale", 1.0, "Length of each step's translation (monocular VO cannot observe it; "
          "1 = unit-norm steps).", float_range=(0.0, 1e6)),
    Param("ground_truth_topic", "", "Evaluation only: a PoseStamped topic whose positions at "
          "the frames' stamps give each step's length (else `scale` is used). Monocular only.",
          read_only=True),
    Param("stereo", False, "Metric odometry from a rectified stereo pair: subscribe "
          "`<left>/matches` (the left camera's sequential matches), `<left>/<right>/matches` "
          "(left:right), `<left>/camera_info` and `<right>/camera_info` (the baseline in the "
          "right one's P) instead of `matches` and `camera_info`; `scale` and `rectified` do "
          "not apply.", read_only=True),
    Param("left", "cam0", "stereo: the left camera's name (as the matcher's `cameras`).",
          read_only=True),
    Param("right", "cam1", "stereo: the right camera's name.", read_only=True),
    Param("min_stereo_points", 15, "stereo: fewer usable stereo matches at frame 0 than this: "
          "the step fails (pose kept).", int_range=(4, 100000)),
    Param("max_row_difference_px", 1.5, "stereo: stereo matches whose rows differ more are "
          "outliers; a median above it means the pair is not rectified (the step fails).",
          float_range=(0.01, 100.0)),
    Param("min_disparity_px", 1.0, "stereo: stereo matches with less disparity are too far "
          "for a metric depth and are not used.", float_range=(0.01, 1000.0)),
    *(replace(p, default=_QOS[p.name][0], description=_QOS[p.name][1] or p.description)
      for p in QOS_PARAMS),
    *DIAGNOSTICS_PARAMS,
    *MANAGED_PARAMS,
)
DEFAULT_CHILD_FRAME = "camera"
MAX_NAMED_FRAMES = 8  # frame_ids of matches named in a warning (beyond: a broken publisher)

HELP = usage("clidd-vo", SUMMARY, PARAMS, TOPICS)


def tf_message_class():
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


def stereo_cameras(left: str, right: str) -> tuple[str, str]:
    """(left, right) camera names, each one ROS name token (their topics are ``<left>/matches``
    and ``<left>/<right>/matches``, as the matcher's rig mode names them); StartupError
    otherwise. (clidd_ros.rig has the same rule, but importing it loads torch.)"""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_topic_name import validate_topic_name

    if not left or not right or left == right or "/" in left + right:
        raise StartupError(f"left={left!r}, right={right!r}: stereo needs two different camera "
                           "names, each one name token (as the matcher's cameras)")
    try:
        validate_topic_name(f"{left}/{right}/matches")
    except InvalidTopicNameException as exc:
        raise StartupError(f"left={left!r}, right={right!r}: not camera names ({exc})") from exc
    return left, right


def _node_class():
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import SetParametersResult
    from sensor_msgs.msg import CameraInfo, PointCloud2

    class VoNode(NodeBody):
        """The vo node (see the module docstring)."""

        NODE_NAME = NODE_NAME
        PARAMS = PARAMS

        def __init__(self, context=None, **kwargs):
            self.tracker = None
            super().__init__(context=context, **kwargs)

        # -- phases (NodeBody: configure, activate, deactivate, cleanup) --------------------
        def _load(self, values) -> None:
            settings = VOSettings().updated(values)
            reason = settings.problem()
            if reason:
                raise StartupError(reason)
            self._odom_frame = values["odom_frame_id"]
            self._child_frame = values["child_frame_id"]
            self._stereo_counts = {}
            if values["stereo"]:
                if values["ground_truth_topic"]:
                    raise StartupError("ground_truth_topic gives monocular steps their length; "
                                       "with stereo: true the stereo pair measures it (leave "
                                       "ground_truth_topic empty)")
                self._cameras = stereo_cameras(values["left"], values["right"])
                self.tracker = StereoMatchesOdometry(settings)
                self._stereo_counts = self.tracker.stereo_counts  # outlives the tracker
            else:
                ground_truth = GroundTruthScale() if values["ground_truth_topic"] else None
                self.tracker = MatchesOdometry(settings, values["rectified"], ground_truth)
            self.health = Health(self.get_logger(), ("received", "tracked", "failures",
                                                     "gaps"), warn_on=("failures", "gaps"))
            self._last_step = None
            self._camera_frames: list[str] = []  # frame_ids of the matches heard
            self._tf_cls = tf_message_class() if values["publish_tf"] else None
            if self._tf_cls is None and values["publish_tf"]:
                self.get_logger().info("tf2_msgs is not installed: publishing no TF "
                                       "(odom and pose are published)")

        def _start(self, values) -> None:
            # Nothing runs outside the executor, so deactivate finishes no work (_stop only
            # forgets waiting stereo matches): the trajectory goes on from the last pose at the
            # next activate (the skipped messages a gap).
            self._odom_pub = self.create_publisher(
                Odometry, "odom", 10, event_callbacks=logged_matches(self, "odom", publisher=True))
            self._pose_pub = self.create_publisher(
                PoseStamped, "pose", 10,
                event_callbacks=logged_matches(self, "pose", publisher=True))
            self._tf_pub = None
            if self._tf_cls is not None:
                self._tf_pub = self.create_publisher(self._tf_cls, "/tf", 100)
            qos = qos_profile(values["qos_depth"], values["qos_reliability"])
            calibration = qos_profile(1, "best_effort")
            stereo = isinstance(self.tracker, StereoMatchesOdometry)
            left, right = self._cameras if stereo else ("", "")
            matches = f"{left}/matches" if stereo else "matches"
            self._subscriptions_kept = [
                self.create_subscription(
                    PointCloud2, matches, self._on_matches, qos,
                    event_callbacks=logged_matches(self, matches, publisher=False)),
                self.create_subscription(CameraInfo, f"{left}/camera_info" if stereo else
                                         "camera_info", self.tracker.set_camera_info,
                                         calibration),
            ]
            if stereo:
                self._subscriptions_kept += [
                    self.create_subscription(
                        PointCloud2, f"{left}/{right}/matches", self._on_stereo_matches, qos,
                        event_callbacks=logged_matches(self, f"{left}/{right}/matches",
                                                       publisher=False)),
                    self.create_subscription(CameraInfo, f"{right}/camera_info",
                                             self.tracker.set_right_camera_info, calibration),
                ]
            if self.tracker.ground_truth is not None:
                self._subscriptions_kept.append(self.create_subscription(
                    PoseStamped, values["ground_truth_topic"], self._on_ground_truth,
                    qos_profile(100, "reliable")))
            # Callbacks, timer and parameter services share the node's default (mutually
            # exclusive) group, so diagnostics never read the tracker mid-step.
            self.diagnostics = Diagnostics(self, "vo", lambda: "stereo" if stereo else
                                           "monocular", self._diagnostic_values,
                                           values["diagnostics_period"], rate_key="tracked")

        def _stop(self) -> None:
            # Stereo matches still waiting for their sequential step will not get it.
            if isinstance(self.tracker, StereoMatchesOdometry):
                self.tracker.drain_stereo()

        def _unload(self) -> None:
            self.tracker = None

        def counted(self) -> dict[str, int]:
            return {**self.health.counters.snapshot(), **self._stereo_counts}

        def _on_stereo_matches(self, msg) -> None:
            problem = self.tracker.add_stereo(msg)
            if problem:
                self.health.warn(f"a stereo matches message is malformed ({problem}); "
                                 "skipped (counted in stereo_malformed)")

        def _on_ground_truth(self, msg) -> None:
            p = msg.pose.position
            self.tracker.ground_truth.add((msg.header.stamp.sec, msg.header.stamp.nanosec),
                                          (p.x, p.y, p.z))

        def _on_matches(self, msg) -> None:
            received = time.perf_counter()
            self.health.counters.add("received")
            try:
                self._track(msg)
            except Exception as exc:  # the node must outlive any single message
                self.health.failed(exc)
                return
            self.health.latency.add((time.perf_counter() - received) * 1e3)

        def _track(self, msg) -> None:
            gaps = self.tracker.gaps
            record = self.tracker.process(msg)
            self._last_step = record.step
            frames = self._camera_frames  # each new frame_id is said once
            if record.frame_id not in frames and len(frames) < MAX_NAMED_FRAMES:
                if frames:
                    self.get_logger().warning(
                        f"{self.resolve_topic_name('matches')}: matches of frame_id "
                        f"{record.frame_id!r} after {frames[-1]!r}: this node tracks one "
                        "camera, and two on one topic give one trajectory of both; run a vo "
                        "node per camera (remap its matches)")
                frames.append(record.frame_id)
            if self.tracker.gaps > gaps:
                self.health.counters.add("gaps")
                self.health.warn("a matches message is missing (its frame 0 is not the "
                                 "previous message's frame 1): the trajectory skips a step")
            if not record.step.ok:
                self.health.counters.add("failures")
                detail = record.step.detail or self.tracker.camera_error
                detail = f": {detail}" if detail else ""
                self.health.warn(f"no pose for this frame pair ({record.step.reason}, "
                                 f"{record.step.matches} matches, {record.step.inliers} "
                                 f"inliers){detail}; keeping the last pose")
                return
            child = self._child_frame or record.frame_id or DEFAULT_CHILD_FRAME
            self._odom_pub.publish(odometry_message(record, Odometry, self._odom_frame, child))
            self._pose_pub.publish(pose_stamped_message(record, PoseStamped, self._odom_frame))
            if self._tf_pub is not None:
                self._tf_pub.publish(transform_message(record, self._tf_cls, self._odom_frame,
                                                       child))
            self.health.counters.add("tracked")  # last: a message that raised is only failed

        def _on_set_parameters(self, changes) -> SetParametersResult:
            reason = check_params(PARAMS, changes)
            if self.tracker is None:  # unconfigured: the next configure applies the values
                return SetParametersResult(successful=reason is None, reason=reason or "")
            settings = self.tracker.vo.settings.updated({c.name: c.value for c in changes})
            reason = reason or settings.problem()
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            self.tracker.vo.settings = settings
            return SetParametersResult(successful=True)

        def _diagnostic_values(self):
            level, message, values = self.health.report()
            step = self._last_step
            vo = self.tracker.vo
            stereo = isinstance(self.tracker, StereoMatchesOdometry)
            values = {**values, "inliers": step.inliers if step else 0,
                      "inlier_ratio": float(step.inlier_ratio) if step else float("nan"),
                      "matches": step.matches if step else 0,
                      **{f"failures_{reason}": vo.failures[reason] for reason in
                         (STEREO_FAILURE_REASONS if stereo else FAILURE_REASONS)},
                      "camera_info": ("unusable" if self.tracker.camera_error else
                                      "none yet" if self.tracker.camera is None else "ok"),
                      "tf": "on" if self._tf_pub is not None else "off"}
            if stereo:
                rig = self.tracker.rig
                values = {**values, **self._stereo_counts,
                          "stereo_points": step.stereo_points if step else 0,
                          "baseline_m": rig.baseline if rig else float("nan")}
            if self.tracker.camera_error:
                level, message = 2, f"camera_info unusable: {self.tracker.camera_error}"
            return level, message, values

    return VoNode


def make_node(context=None, **kwargs):
    """A VoNode in ``context`` (rclpy must be initialised); kwargs go to rclpy Node."""
    return build_node(_node_class(), context, **kwargs)


def main(args=None) -> int:
    return run_node(args, "clidd-vo", HELP, make_node)


if __name__ == "__main__":
    raise SystemExit(main())
