"""clidd matcher node: features PointCloud2 messages -> matches PointCloud2.

``mode: sequential`` matches each message on ``features`` with the previous one;
``mode: pair`` matches ``features0`` with ``features1`` (stereo, two cameras), paired by
approximate time (``slop``). Matching runs on a :class:`~clidd_ros.nodes.common.NewestWorker`,
so a slow match drops stale work (counted) instead of queueing it. Features messages lost
inside DDS are counted per input topic from publication sequence gaps (in sequential mode each
one widens the frame gap of a match). Thin glue over :class:`clidd_ros.pipeline.FrameMatcher`.
"""
from __future__ import annotations

import threading
import time
from collections import deque

from ..matching import METHODS
from ..pipeline import (
    ApproximateSync,
    FrameMatcher,
    Incompatible,
    MalformedInput,
    MatchSettings,
    SequentialPairs,
    decode_features,
    draw_matches,
    stamp_seconds,
)
from .common import (
    DIAGNOSTICS_PARAMS,
    MANAGED_PARAMS,
    QOS_PARAMS,
    Diagnostics,
    Health,
    NewestWorker,
    NodeBody,
    Param,
    SequenceGaps,
    StartupError,
    build_node,
    check_params,
    logged_matches,
    qos_profile,
    run_node,
    usage,
)

NODE_NAME = "clidd_matcher"
SUMMARY = ("Matches CLIDD features between consecutive frames (mode sequential) or between two "
           "synchronised cameras (mode pair) and publishes them as a PointCloud2 on `matches`.")
TOPICS = (
    "sub  features                sensor_msgs/PointCloud2  (mode sequential)",
    "sub  features0, features1    sensor_msgs/PointCloud2  (mode pair)",
    "sub  image | image0, image1  sensor_msgs/Image        (only with publish_debug_image)",
    "pub  matches                 sensor_msgs/PointCloud2  (msg_adapters layout)",
    "pub  matches/debug_image     sensor_msgs/Image bgr8   (only with publish_debug_image)",
    "pub  /diagnostics            diagnostic_msgs/DiagnosticArray",
)
DEBUG_IMAGES_KEPT = 8

PARAMS = (
    Param("mode", "sequential", "sequential: each frame against the previous one on "
          "`features`; pair: `features0` against `features1`, approximately time-synchronised.",
          choices=("sequential", "pair"), read_only=True),
    Param("method", "dual_softmax", "Matching rule: dual_softmax (the paper's) or mnn "
          "(mutual nearest neighbours).", choices=METHODS),
    Param("temperature", 20.0, "Dual-softmax temperature t (scores are softmax(t S) twice).",
          float_range=(0.01, 1000.0)),
    Param("threshold", 0.01, "dual_softmax: minimum match probability; mnn: minimum cosine "
          "similarity (0 disables).", float_range=(0.0, 1.0)),
    Param("ratio", 0.0, "mnn only: Lowe ratio test on descriptor distances; 0 disables.",
          float_range=(0.0, 1.0)),
    Param("slop", 0.05, "mode pair: largest stamp difference (s) of two frames paired.",
          float_range=(0.0, 10.0)),
    Param("sync_queue_size", 10, "mode pair: frames kept per side while waiting for a partner.",
          int_range=(1, 1000), read_only=True),
    Param("publish_debug_image", False, "Publish `matches/debug_image` (side-by-side lines); "
          "subscribes to the image topic(s) only when true.", read_only=True),
    *QOS_PARAMS,
    *DIAGNOSTICS_PARAMS,
    *MANAGED_PARAMS,
)

HELP = usage("clidd-matcher", SUMMARY, PARAMS, TOPICS)


def _node_class():
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from sensor_msgs.msg import Image, PointCloud2

    from msg_adapters import (
        AdapterError,
        check_finite,
        image_msg_to_extractor_input,
        numpy_to_image,
    )

    class MatcherNode(NodeBody):
        """The matcher node (see the module docstring)."""

        NODE_NAME = NODE_NAME
        PARAMS = PARAMS

        def __init__(self, context=None, **kwargs):
            self.matcher = None
            self._sync_lock = threading.Lock()
            super().__init__(context=context, **kwargs)

        # -- phases (NodeBody: configure, activate, deactivate, cleanup) --------------------
        def _load(self, values) -> None:
            try:
                matcher = FrameMatcher(MatchSettings().updated(values))
            except ValueError as exc:
                raise StartupError(str(exc)) from exc
            self._pair_mode = values["mode"] == "pair"
            self._sides = ("0", "1") if self._pair_mode else ("",)
            self._lost_keys = [f"lost_in_transport_features{side}" for side in self._sides]
            self.health = Health(self.get_logger(), ("received", "matched", "malformed",
                                                     "incompatible", "unpaired",
                                                     "debug_without_images", *self._lost_keys),
                                 warn_on=("malformed", "incompatible"))
            self._sync = ApproximateSync(values["slop"], values["sync_queue_size"])
            self.matcher = matcher
            self.worker = NewestWorker(self._process, self.health.dropped, self.health.failed,
                                       name="clidd-matcher")

        def _start(self, values) -> None:
            sides = self._sides
            self._gaps = [SequenceGaps() for _ in sides]  # new subscriptions: new numbers
            self._pairs = SequentialPairs()  # no pair across an inactive stretch
            self._matches_pub = self.create_publisher(
                PointCloud2, "matches", 10,
                event_callbacks=logged_matches(self, "matches", publisher=True))
            qos = qos_profile(values["qos_depth"], values["qos_reliability"])
            group = MutuallyExclusiveCallbackGroup()  # the synchroniser sees one at a time
            self._subscriptions_kept = [
                self.create_subscription(PointCloud2, f"features{side}",
                                         self._features_callback(index), qos,
                                         callback_group=group, event_callbacks=logged_matches(
                                             self, f"features{side}", publisher=False))
                for index, side in enumerate(sides)]
            self._images: dict[int, deque] = {}
            self._debug_pub = None
            if values["publish_debug_image"]:
                self._debug_pub = self.create_publisher(Image, "matches/debug_image", 1)
                for index, side in enumerate(sides):
                    self._images[index] = deque(maxlen=DEBUG_IMAGES_KEPT)
                    self._subscriptions_kept.append(self.create_subscription(
                        Image, f"image{side}", lambda msg, kept=self._images[index]:
                        kept.append(msg), qos, callback_group=group))
            self.diagnostics = Diagnostics(
                self, "matcher", lambda: self.matcher.settings.method,
                self._diagnostic_values, values["diagnostics_period"], rate_key="matched")
            self.worker.resume()

        def _stop(self) -> None:
            self.worker.pause()  # the pair in progress is published, the waiting one dropped
            with self._sync_lock:  # what waits for a partner now will never get one
                waiting = self._sync.drain()
            if waiting:
                self.health.counters.add("unpaired", waiting)

        def _unload(self) -> None:
            self.worker.stop()
            self.matcher = None

        # -- frames -----------------------------------------------------------------------
        def _features_callback(self, side: int):
            def callback(msg, info) -> None:
                self.health.counters.add("received")
                lost = self._gaps[side].lost(info)
                if lost:
                    self.health.counters.add(self._lost_keys[side], lost)
                if not self._pair_mode:
                    self.worker.put((msg,))
                    return
                with self._sync_lock:
                    before = self._sync.unpaired
                    pair = self._sync.add(side, stamp_seconds(msg.header), msg)
                    unpaired = self._sync.unpaired - before
                if unpaired:
                    self.health.counters.add("unpaired", unpaired)
                if pair is not None:
                    self.worker.put(pair)
            return callback

        def _process(self, messages: tuple, received: float) -> None:
            try:
                frames = [decode_features(msg) for msg in messages]
                for frame in frames:  # NaN similarities would make any match arbitrary
                    check_finite(frame)
            except (MalformedInput, AdapterError) as exc:
                self.health.counters.add("malformed")
                self.health.warn(f"skipped a malformed features message: {exc}")
                return
            pair = tuple(frames) if self._pair_mode else self._pairs.push(frames[0])
            if pair is None:  # the first frame: nothing to match it with yet
                self.health.counters.add("unpaired")
                return
            result = self.matcher.match(*pair)
            if isinstance(result, Incompatible):
                self.health.counters.add("incompatible")
                if result.warn:
                    self.get_logger().warning(result.reason)
                return
            self._matches_pub.publish(result.message)
            self.health.latency.add((time.perf_counter() - received) * 1e3)
            self.health.counters.add("matched")
            if self._debug_pub is not None:
                self._publish_debug(result)

        def _publish_debug(self, result) -> None:
            sides = (0, 1) if self._pair_mode else (0, 0)
            images = [self._find_image(side, frame.header) for side, frame in
                      zip(sides, (result.frame0, result.frame1), strict=True)]
            if any(image is None for image in images):
                # The images of these frames have not arrived, are gone or did not convert.
                self.health.counters.add("debug_without_images")
                return
            canvas = draw_matches(images[0], images[1], result.frame0.keypoints[result.idx0],
                                  result.frame1.keypoints[result.idx1])
            self._debug_pub.publish(numpy_to_image(canvas, "bgr8", result.frame1.header))

        def _find_image(self, side: int, header):
            stamp = (header.stamp.sec, header.stamp.nanosec)
            for msg in list(self._images[side]):
                if (msg.header.stamp.sec, msg.header.stamp.nanosec) == stamp:
                    try:
                        return image_msg_to_extractor_input(msg)
                    except AdapterError:
                        return None
            return None

        # -- parameters -------------------------------------------------------------------
        def _on_set_parameters(self, changes) -> SetParametersResult:
            reason = check_params(PARAMS, changes)
            if self.matcher is None:  # unconfigured: the next configure applies the values
                return SetParametersResult(successful=reason is None, reason=reason or "")
            values = {change.name: change.value for change in changes}
            settings = self.matcher.settings.updated(values)
            reason = reason or settings.problem()
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            self.matcher.settings = settings
            if "slop" in values:
                with self._sync_lock:
                    self._sync.slop = values["slop"]
            return SetParametersResult(successful=True)

        # -- diagnostics ------------------------------------------------------------------
        def _diagnostic_values(self):
            level, message, values = self.health.report()
            settings = self.matcher.settings
            return level, message, {
                **values, "mode": "pair" if self._pair_mode else "sequential",
                "method": settings.method, "temperature": settings.temperature,
                "threshold": settings.threshold, "ratio": settings.ratio,
            }

    return MatcherNode


def make_node(context=None, **kwargs):
    """A MatcherNode in ``context`` (rclpy must be initialised); kwargs go to rclpy Node."""
    return build_node(_node_class(), context, **kwargs)


def main(args=None) -> int:
    return run_node(args, "clidd-matcher", HELP, make_node)


if __name__ == "__main__":
    raise SystemExit(main())
