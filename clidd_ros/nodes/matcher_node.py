"""clidd matcher node: features PointCloud2 messages -> matches PointCloud2.

``mode: sequential`` matches each message on ``features`` with the previous one;
``mode: pair`` matches ``features0`` with ``features1`` (stereo, two cameras), paired by
approximate time (``slop``). Matching runs on a :class:`~clidd_ros.nodes.worker.NewestWorker`,
so a slow match drops stale work (counted) instead of queueing it. Features messages lost
inside DDS are counted per input topic from publication sequence gaps (in sequential mode each
one widens the frame gap of a match). Thin glue over :class:`clidd_ros.pipeline.FrameMatcher`.

``mode: rig`` is pair mode for a camera rig in one node: each of ``cameras`` subscribes
``<cam>/features``; :class:`clidd_ros.rig.RigSync` groups the frames of one instant (stamps
within ``slop``) into a set, and each set matches the listed ``pairs`` (``a:b`` on
``<a>/<b>/matches``) and, with ``sequential: true``, each camera's frame with its previous one
(on ``<cam>/matches``). Counters per camera and per output (``a:b``, ``<cam>:sequential``;
/diagnostics ``matcher <name>``, exit line ``<name>.<counter>``); a set overwritten before it
is matched is a drop of each of its cameras.
"""
from __future__ import annotations

import threading
import time
from collections import deque

import torch

from ..matching import METHODS
from ..pipeline import (
    AUTO_METHOD,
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
from ..rig import RigError, RigSync, parse_cameras, parse_pairs
from .body import NodeBody, StartupError, build_node
from .diagnostics import Diagnostics, Health
from .params import DIAGNOSTICS_PARAMS, MANAGED_PARAMS, QOS_PARAMS, Param, check_params, usage
from .rig_input import RigInput
from .run import run_node
from .transport import SequenceGaps, logged_matches, qos_profile
from .worker import Counters, LatencyWindow, NewestWorker

NODE_NAME = "clidd_matcher"
SUMMARY = ("Matches CLIDD features between consecutive frames (mode sequential) or between two "
           "synchronised cameras (mode pair) and publishes them as a PointCloud2 on `matches`.")
TOPICS = (
    "sub  features                sensor_msgs/PointCloud2  (mode sequential)",
    "sub  features0, features1    sensor_msgs/PointCloud2  (mode pair)",
    "sub  image | image0, image1  sensor_msgs/Image        (only with publish_debug_image)",
    "sub  <cam>/features          sensor_msgs/PointCloud2  (mode rig, per camera)",
    "pub  matches                 sensor_msgs/PointCloud2  (msg_adapters layout)",
    "pub  <a>/<b>/matches         sensor_msgs/PointCloud2  (mode rig, per pair a:b)",
    "pub  <cam>/matches           sensor_msgs/PointCloud2  (mode rig with sequential)",
    "pub  matches/debug_image     sensor_msgs/Image bgr8   (only with publish_debug_image)",
    "pub  /diagnostics            diagnostic_msgs/DiagnosticArray",
)
DEBUG_IMAGES_KEPT = 8

PARAMS = (
    Param("mode", "sequential", "sequential: each frame against the previous one on "
          "`features`; pair: `features0` against `features1`, approximately time-synchronised; "
          "rig: the sets of `<cam>/features` of the cameras, matched as pairs and sequential "
          "say.", choices=("sequential", "pair", "rig"), read_only=True),
    Param("method", AUTO_METHOD, "Matching rule: auto (per variant, the settings measured for "
          "its shipped weights on real pairs, from the weights manifest; dual_softmax with the "
          "values below for a variant without them), dual_softmax (the paper's) or mnn "
          "(mutual nearest neighbours) with the values below.", choices=(AUTO_METHOD, *METHODS)),
    Param("temperature", 20.0, "Dual-softmax temperature t (scores are softmax(t S) twice).",
          float_range=(0.01, 1000.0)),
    Param("threshold", 0.01, "dual_softmax: minimum match probability; mnn: minimum cosine "
          "similarity (0 disables).", float_range=(0.0, 1.0)),
    Param("ratio", 0.0, "mnn only: Lowe ratio test on descriptor distances; 0 disables.",
          float_range=(0.0, 1.0)),
    Param("threads", 1, "torch threads for matching, set for the whole process at configure: "
          "matching is memory-bound, and with the other core of a 2-core CPU busy one thread "
          "was about 1.5x faster than two; 0 keeps torch's default.", int_range=(0, 1024),
          read_only=True),
    Param("slop", 0.05, "mode pair: largest stamp difference (s) of two frames paired; mode "
          "rig: of the frames of one set.", float_range=(0.0, 10.0)),
    Param("sync_queue_size", 10, "mode pair: frames kept per side while waiting for a partner; "
          "mode rig: sets kept open.", int_range=(1, 1000), read_only=True),
    Param("publish_debug_image", False, "Publish `matches/debug_image` (side-by-side lines); "
          "subscribes to the image topic(s) only when true (not in mode rig).", read_only=True),
    Param("cameras", ["cam0", "cam1"], "mode rig: the cameras; each subscribes "
          "`<name>/features`.", read_only=True),
    Param("pairs", ["cam0:cam1"], "mode rig: camera pairs (CAMERA:CAMERA) matched within each "
          "set, published on `<a>/<b>/matches`; [\"\"] = none.", read_only=True),
    Param("sequential", False, "mode rig: also match each camera's frame with its previous one, "
          "published on `<cam>/matches`.", read_only=True),
    Param("sync_timeout", 0.05, "mode rig: seconds a set waits for its missing cameras before "
          "it is matched without them (its frames counted as unsynced).",
          float_range=(0.001, 60.0), read_only=True),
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

    class MatcherNode(RigInput, NodeBody):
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
            if values["threads"]:
                torch.set_num_threads(values["threads"])
            self._rig = values["mode"] == "rig"
            if self._rig:
                self._load_rig(values, matcher)
                return
            self._pair_mode = values["mode"] == "pair"
            self._sides = ("0", "1") if self._pair_mode else ("",)
            self._lost_keys = [f"lost_in_transport_features{side}" for side in self._sides]
            self.health = Health(self.get_logger(), ("received", "matched", "malformed",
                                                     "incompatible", "unpaired",
                                                     "debug_without_images", *self._lost_keys),
                                 warn_on=("malformed", "incompatible"))
            self._sync = ApproximateSync(values["slop"], values["sync_queue_size"])
            self.matcher = matcher
            self.worker = NewestWorker(self._process, self.health.dropped, self._frame_failed,
                                       name="clidd-matcher")

        def _start(self, values) -> None:
            if self._rig:
                self._start_rig(values)
                return
            sides = self._sides
            self._gaps = [SequenceGaps(self.get_logger(), self.resolve_topic_name(
                f"features{side}"), count_publishers=self.count_publishers)
                for side in sides]  # new subscriptions: new numbers
            self._pairs = SequentialPairs()  # no pair across an inactive stretch
            self._sources_named = 1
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
            if self._rig:
                self._drain_sets()
                return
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
                lost = self._gaps[side].lost(info, msg)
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
            pair = tuple(frames) if self._pair_mode else self._sequential_pair(frames[0])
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

        def _sequential_pair(self, frame):
            """The frame and the previous one of its frame_id: cameras that share the
            features topic are each matched with themselves, never with each other."""
            pair = self._pairs.push(frame, frame.frame_id)
            sources = self._pairs.sources
            if len(sources) > self._sources_named:
                self._sources_named = len(sources)
                if len(sources) > 1:
                    self.get_logger().info(
                        f"{self.resolve_topic_name('features')} carries frames of "
                        f"{len(sources)} frame_ids ({', '.join(repr(s) for s in sources[:8])}"
                        f"{', ...' if len(sources) > 8 else ''}): each frame is matched with "
                        "the previous one of its own frame_id")
            return pair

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

        # -- mode rig ---------------------------------------------------------------------
        def _load_rig(self, values, matcher) -> None:
            try:
                cameras = parse_cameras(values["cameras"])
                if cameras == ("",):
                    raise RigError('mode rig needs camera names (cameras: [""] is the '
                                   "extractor's single camera)")
                pairs = parse_pairs(values["pairs"], cameras)
            except RigError as exc:
                raise StartupError(str(exc)) from exc
            if not pairs and not values["sequential"]:
                raise StartupError("mode rig with no pairs and sequential false has nothing "
                                   "to match")
            if values["publish_debug_image"]:
                raise StartupError("publish_debug_image is not available in mode rig")
            self._rig_cameras, self._rig_pairs = cameras, pairs
            self._sequential = values["sequential"]
            self._outputs = {
                **({f"{camera}:sequential": _topic(camera) for camera in cameras}
                   if self._sequential else {}),
                **{f"{a}:{b}": _topic(a, b) for a, b in pairs}}
            self.health = Health(self.get_logger(), ("sets", "matched", "incompatible"),
                                 warn_on=("incompatible",))
            self._cameras = {camera: Health(self.get_logger(), (
                "received", "processed", "lost_in_transport", "malformed", "unsynced"),
                warn_on=("malformed", "unsynced")) for camera in cameras}
            self._output_counts = {name: Counters("matched", "incompatible", "unpaired")
                                   for name in self._outputs}
            self._output_ms = {name: LatencyWindow() for name in self._outputs}
            self._sync = RigSync(cameras, values["slop"], values["sync_timeout"],
                                 values["sync_queue_size"])
            self.matcher = matcher
            self.worker = NewestWorker(self._process_set, self._dropped_set, self._frame_failed,
                                       name="clidd-matcher", drop_with_item=True)

        def _start_rig(self, values) -> None:
            self._gaps_of = {camera: SequenceGaps(self.get_logger(), self.resolve_topic_name(
                f"{camera}/features"), count_publishers=self.count_publishers)
                for camera in self._rig_cameras}
            self._pairs = SequentialPairs()  # no pair across an inactive stretch
            self._publishers_of = {name: self.create_publisher(
                PointCloud2, topic, 10,
                event_callbacks=logged_matches(self, topic, publisher=True))
                for name, topic in self._outputs.items()}
            qos = qos_profile(values["qos_depth"], values["qos_reliability"])
            group = MutuallyExclusiveCallbackGroup()
            for camera in self._rig_cameras:
                topic = f"{camera}/features"
                self.create_subscription(
                    PointCloud2, topic, self._rig_callback(camera), qos, callback_group=group,
                    event_callbacks=logged_matches(self, topic, publisher=False))
            self.create_timer(values["sync_timeout"] / 2, self._expire_sets, callback_group=group)
            self.diagnostics = Diagnostics(
                self, "matcher", lambda: self.matcher.settings.method,
                self._diagnostic_values, values["diagnostics_period"], rate_key="matched",
                parts=self._part_diagnostics)
            self.worker.resume()


        def _process_set(self, frame_set, received: float) -> None:
            frames = {}
            for camera, frame in frame_set.frames.items():
                health = self._cameras[camera]
                try:
                    frames[camera] = decode_features(frame.item)
                    check_finite(frames[camera])
                except (MalformedInput, AdapterError) as exc:
                    frames.pop(camera, None)
                    health.counters.add("malformed")
                    health.warn(f"{camera}: skipped a malformed features message: {exc}")
                    continue
                health.counters.add("processed")
            jobs = []
            if self._sequential:
                jobs += [(f"{camera}:sequential", self._pairs.push(frames[camera], camera))
                         for camera in self._rig_cameras if camera in frames]
            jobs += [(f"{a}:{b}", (frames[a], frames[b]) if a in frames and b in frames
                      else None) for a, b in self._rig_pairs]
            for name, pair in jobs:
                self._match_output(name, pair, frame_set.opened)

        def _match_output(self, name: str, pair, opened: float) -> None:
            counts = self._output_counts[name]
            if pair is None:  # a camera missing from the set, or a camera's first frame
                counts.add("unpaired")
                return
            result = self.matcher.match(*pair)
            if isinstance(result, Incompatible):
                counts.add("incompatible")
                self.health.counters.add("incompatible")
                if result.warn:
                    self.get_logger().warning(f"{name}: {result.reason}")
                return
            self._publishers_of[name].publish(result.message)
            latency_ms = (time.monotonic() - opened) * 1e3
            self._output_ms[name].add(latency_ms)
            self.health.latency.add(latency_ms)
            counts.add("matched")
            self.health.counters.add("matched")

        def counted(self) -> dict[str, int]:
            if not self._rig:
                return self.health.counters.snapshot()
            return self._rig_counted({**{camera: health.counters for camera, health
                                         in self._cameras.items()}, **self._output_counts})

        def _part_diagnostics(self):
            parts = {camera: health.report() for camera, health in self._cameras.items()}
            for name, counters in self._output_counts.items():
                p50, p99 = self._output_ms[name].percentiles(50, 99)
                parts[name] = (0, "ok", {"latency_p50_ms": p50, "latency_p99_ms": p99,
                                         **counters.snapshot()})
            return parts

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
            settings, used = self.matcher.settings, self.matcher.last_used
            mode = "rig" if self._rig else "pair" if self._pair_mode else "sequential"
            return level, message, {
                **values, "mode": mode,
                "method": settings.method, "temperature": settings.temperature,
                "threshold": settings.threshold, "ratio": settings.ratio,
                "matched_with": used.describe() if used else "",
                "torch_threads": torch.get_num_threads(),
            }

    return MatcherNode


def _topic(*cameras: str) -> str:
    """Where mode rig publishes: ``<cam>/matches`` (sequential), ``<a>/<b>/matches`` (pair)."""
    return "/".join((*cameras, "matches"))


def make_node(context=None, **kwargs):
    """A MatcherNode in ``context`` (rclpy must be initialised); kwargs go to rclpy Node."""
    return build_node(_node_class(), context, **kwargs)


def main(args=None) -> int:
    return run_node(args, "clidd-matcher", HELP, make_node)


if __name__ == "__main__":
    raise SystemExit(main())
