"""clidd extractor node: sensor_msgs/Image (or CompressedImage) -> features PointCloud2.

Thin rclpy glue over :class:`clidd_ros.pipeline.FeaturePipeline`. Subscription callbacks only
hand the message to a :class:`~clidd_ros.nodes.worker.NewestWorker`, which extracts on its own
thread: when images come faster than they can be processed the newest wins and the ones it
replaced are counted as dropped, so latency never builds up. The worker is the only thread
that touches torch: models are built, warmed up and swapped there too (``worker.call``).

Ready before subscribing: with ``warmup_size`` (the camera's [width, height]) the node makes
its start-up choices at that size while it starts (``FeaturePipeline.warm_up``: variant auto's
timing, backend auto's, a first extraction) and creates its subscriptions only then, logging
one ``ready:`` line; a replay that waits for the subscription loses no frame to them. With
``[0, 0]`` it subscribes at once and says loudly that the first image makes those choices.
SIGINT/SIGTERM interrupt a timing in progress (the frame is counted as dropped).

``variant: auto`` runs the fastest variant until the first image (after start-up, or after
``variant`` or another extractor setting was set while it is auto), unless ``warmup_size``
chose at start-up; the worker then times the candidates at that image's size
(``FeaturePipeline``, up to ~10 s, before that frame, with a progress line per variant),
swaps the chosen one in, logs the table and reports the choice in ``variant_selected`` and
/diagnostics. Without ``target_fps`` or ``latency_budget_ms`` it is a start-up error.

A camera rig (``cameras: [cam0, cam1, ...]``): each camera subscribes ``<cam>/image`` (or
``<cam>/image/compressed``) and publishes ``<cam>/features``. :class:`clidd_ros.rig.RigSync`
groups the frames whose stamps agree within ``sync_slop`` into sets, and the worker extracts
a set in one batch (``FeaturePipeline.process_set``); a set whose missing cameras cannot come
any more, or do not come within ``sync_timeout``, is processed without them and its frames
counted as ``unsynced``. Newest-only holds for sets: one overwritten before it was processed
is a drop of each of its cameras. Counters and latency per camera (/diagnostics ``extractor
<cam>``, and on the exit line as ``<cam>.received`` ...) besides the batch's.
"""
from __future__ import annotations

import threading
import time

from ..backends import BACKENDS
from ..model.config import VARIANTS
from ..pipeline import (
    AUTO_VARIANT,
    DESCRIPTOR_ENCODINGS,
    ExtractorSettings,
    FeaturePipeline,
    MalformedInput,
    draw_keypoints,
)
from ..rig import DEFAULT_CAMERAS, RigError, RigSync, parse_cameras
from .body import NodeBody, StartupError, build_node
from .diagnostics import Diagnostics, Health
from .params import DIAGNOSTICS_PARAMS, MANAGED_PARAMS, QOS_PARAMS, Param, check_params, usage
from .rig_input import RigInput
from .run import run_node
from .transport import SequenceGaps, logged_matches, qos_profile
from .worker import LatencyWindow, NewestWorker

NODE_NAME = "clidd_extractor"
SUMMARY = ("CLIDD keypoints and descriptors for every image on `image` (or `image/compressed`), "
           "published as a PointCloud2 on `features`.")
TOPICS = (
    "sub  image                   sensor_msgs/Image            (transport: raw)",
    "sub  image/compressed        sensor_msgs/CompressedImage  (transport: compressed)",
    "pub  features                sensor_msgs/PointCloud2      (msg_adapters layout)",
    "pub  features/debug_image    sensor_msgs/Image bgr8       (when enabled or subscribed)",
    "pub  /diagnostics            diagnostic_msgs/DiagnosticArray",
    "with cameras [cam0, ...]: sub <cam>/image (or <cam>/image/compressed), pub <cam>/features "
    "and <cam>/features/debug_image, per camera",
)
CAMERA_COUNTERS = ("received", "processed", "lost_in_transport", "malformed", "unsynced")


PARAMS = (
    Param("transport", "raw", "Input: `image` (raw sensor_msgs/Image) or `image/compressed`.",
          choices=("raw", "compressed"), read_only=True),
    Param("variant", "A48", "CLIDD variant; changing it loads the new network aside and swaps "
          "it in (descriptor dimension 48, 64 or 128). auto = the most accurate variant whose "
          "p90 latency meets the budget, timed at the first image's size (see "
          "variant_selected).", choices=(*VARIANTS, AUTO_VARIANT)),
    Param("target_fps", 0.0, "For variant auto: the frame rate to sustain, i.e. a p90 latency "
          "budget of 1000 / target_fps ms; 0 = unset (auto needs this or latency_budget_ms).",
          float_range=(0.0, 10000.0)),
    Param("latency_budget_ms", 0.0, "For variant auto: the p90 latency budget in ms; wins over "
          "target_fps when > 0; 0 = unset.", float_range=(0.0, 600000.0)),
    Param("variant_selected", "", "Reported by the node (setting it is refused): the variant "
          "auto chose; empty while auto has not chosen yet, or when variant is not auto."),
    Param("weights", "", "Weights: empty = the shipped weights of the variant (sha256-checked), "
          "'random' = random init (tests only), or a path to a .pt/.pth state dict."),
    Param("device", "auto", "auto (CUDA if present, else CPU, logged), cpu, cuda or cuda:N."),
    Param("backend", "auto", "auto, torch, triton (fused description kernel, needs CUDA; auto "
          "picks it there), or a CPU engine: onnxruntime, openvino (pip install .[engines]; "
          "graphs cached in ~/.cache/clidd_ros/engines). On the CPU auto times torch and the "
          "installed engines on the first frame of each size and keeps the fastest (logged, "
          "/diagnostics backend_auto; $CLIDD_CPU_BACKEND pins it).", choices=BACKENDS),
    Param("max_keypoints", 1024, "Most keypoints per image (top scores after NMS).",
          int_range=(1, 65536)),
    Param("nms_radius", 2, "Non-maximum suppression radius in network pixels.",
          int_range=(0, 16)),
    Param("score_threshold", float("-inf"), "Minimum detection logit; -.inf keeps the "
          "max_keypoints best whatever their score."),
    Param("max_image_size", 0, "Longer side the network runs at (input resized down); 0 = "
          "the input size.", int_range=(0, 16384)),
    Param("subpixel", True, "Refine keypoints by a soft-argmax over the NMS window (sub-pixel "
          "positions, what the shipped weights are measured with; off gives the authors' "
          "integer-pixel keypoints)."),
    Param("descriptor_encoding", "float32", "Descriptors on `features`: float32, or int8 "
          "(round(127 v), 4x smaller).", choices=DESCRIPTOR_ENCODINGS),
    Param("publish_debug_image", False, "Always publish `features/debug_image`; when false it "
          "is published only while someone subscribes to it."),
    Param("cameras", list(DEFAULT_CAMERAS), "Camera rig: the camera names; each subscribes "
          "`<name>/image` (or `<name>/image/compressed`) and publishes `<name>/features`, and "
          "the frames of one instant go through the network as one batch. [\"\"] = one camera "
          "on `image` / `features`.", read_only=True),
    Param("sync_slop", 0.01, "Camera rig: largest stamp difference (s) of the frames of one "
          "set.", float_range=(0.0, 10.0), read_only=True),
    Param("sync_timeout", 0.05, "Camera rig: seconds a set waits for its missing cameras "
          "before it is processed without them (its frames counted as unsynced).",
          float_range=(0.001, 60.0), read_only=True),
    Param("warmup_size", [0, 0], "[width, height] of the camera's images: at start-up the "
          "node makes variant auto's and backend auto's choices and a first extraction at "
          "this size, and subscribes only then (logged: ready), so no frame of a replay or "
          "camera is lost to them. [0, 0] = on the first image: subscribed at once, but that "
          "image takes seconds on a new machine and frames meanwhile are dropped.",
          read_only=True),
    *QOS_PARAMS,
    *DIAGNOSTICS_PARAMS,
    *MANAGED_PARAMS,
)

HELP = usage("clidd-extractor", SUMMARY, PARAMS, TOPICS)


def _node_class():
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CompressedImage, Image, PointCloud2

    from msg_adapters import numpy_to_image

    class ExtractorNode(RigInput, NodeBody):
        """The extractor node (see the module docstring)."""

        NODE_NAME = NODE_NAME
        PARAMS = PARAMS

        def __init__(self, context=None, select=None, **kwargs):
            self._select = select
            self.pipeline = None
            self._selected_lock = threading.Lock()
            super().__init__(context=context, **kwargs)

        # -- phases (NodeBody: configure, activate, deactivate, cleanup) --------------------
        def _load(self, values) -> None:
            settings = ExtractorSettings.from_mapping(values)
            try:
                cameras = parse_cameras(values["cameras"])
            except RigError as exc:
                raise StartupError(str(exc)) from exc
            self._rig = None if cameras == DEFAULT_CAMERAS else cameras
            self._warmup_size = _warmup_size(values["warmup_size"])
            if self._rig is None:
                self.health = Health(self.get_logger(), ("received", "processed",
                                                         "lost_in_transport", "malformed"),
                                     warn_on=("malformed",))
            else:  # the batch's counters (sets); each camera's own
                self.health = Health(self.get_logger(), ("sets", "batches"), warn_on=())
                self._cameras = {camera: Health(self.get_logger(), CAMERA_COUNTERS,
                                                warn_on=("malformed", "unsynced"))
                                 for camera in cameras}
                self._batch_sizes, self._batch_ms = LatencyWindow(), LatencyWindow()
            # Every model is built, warmed up and run on the worker thread (see NewestWorker).
            worker = NewestWorker(
                self._process if self._rig is None else self._process_set,
                self.health.dropped if self._rig is None else self._dropped_set,
                self._frame_failed, name="clidd-extractor", drop_with_item=bool(self._rig))
            try:
                # Serialized here: publishing bytes skips rclpy's conversion of the message.
                self.pipeline = worker.call(lambda: FeaturePipeline(
                    settings, values["descriptor_encoding"], select=self._select,
                    serialized=True, progress=self._progress,
                    interrupted=lambda: not self.context.ok()))
                self._log_extractor("started with", "at warmup_size" if self._warmup_size
                                    else "on the first image")
                if self._warmup_size is not None:
                    self._warm_up(worker)
            except (ValueError, RuntimeError) as exc:  # WeightsError is a RuntimeError
                worker.stop()
                self.pipeline = None
                raise StartupError(str(exc)) from exc
            self.worker = worker
            self._publish_debug = values["publish_debug_image"]
            self._extract_ms = LatencyWindow()  # the Extractor's own time, within latency
            self._own_ms = LatencyWindow()  # latency minus that: this node's own cost
            self._report_selected()  # clears a start-up override: only the node sets it

        def _start(self, values) -> None:
            compressed = values["transport"] == "compressed"
            qos = qos_profile(values["qos_depth"], values["qos_reliability"])
            group = MutuallyExclusiveCallbackGroup()  # the rig's sets: one callback at a time
            cameras = self._rig or DEFAULT_CAMERAS
            # new subscriptions: sequence numbers start afresh (set before they exist)
            image_topics = {camera: _topic(camera, "image/compressed" if compressed else "image")
                            for camera in cameras}
            self._gaps_of = {camera: SequenceGaps(self.get_logger(), self.resolve_topic_name(topic),
                                                  count_publishers=self.count_publishers)
                             for camera, topic in image_topics.items()}
            self._gaps = self._gaps_of.get("")
            if self._rig is not None:
                self._sync_lock = threading.Lock()
                self._sync = RigSync(self._rig, values["sync_slop"], values["sync_timeout"])
            self._features_pubs, self._debug_pubs = {}, {}
            for camera in cameras:
                features_topic, image_topic = _topic(camera, "features"), image_topics[camera]
                self._features_pubs[camera] = self.create_publisher(
                    PointCloud2, features_topic, 10,
                    event_callbacks=logged_matches(self, features_topic, publisher=True))
                self._debug_pubs[camera] = self.create_publisher(
                    Image, _topic(camera, "features/debug_image"), 1)
                self.create_subscription(
                    CompressedImage if compressed else Image, image_topic,
                    self._on_image if self._rig is None else self._rig_callback(camera), qos,
                    callback_group=group,
                    event_callbacks=logged_matches(self, image_topic, publisher=False))
            self._features_pub = self._features_pubs.get("")
            self._debug_pub = self._debug_pubs.get("")
            parts = None
            if self._rig is not None:
                self.create_timer(values["sync_timeout"] / 2, self._expire_sets,
                                  callback_group=group)
                parts = self._camera_diagnostics
            self.diagnostics = Diagnostics(
                self, "extractor", lambda: str(self.pipeline.extractor.device),
                self._diagnostic_values, values["diagnostics_period"],
                rate_key="processed" if self._rig is None else "sets", parts=parts)
            self.worker.resume()
            self._log_ready([self.resolve_topic_name(topic) for topic in image_topics.values()])

        def _warm_up(self, worker) -> None:
            """Decide and run at warmup_size on the worker, before anything subscribes."""
            width, height = self._warmup_size
            self.get_logger().info(
                f"warming up at {width}x{height} before subscribing (variant auto and backend "
                "auto time their candidates here: seconds on a machine that has not timed "
                "them)")
            try:
                done = worker.call(lambda: self.pipeline.warm_up(
                    (height, width), len(self._rig) if self._rig else 1))
            except ValueError as exc:  # a size the network cannot take
                raise StartupError(f"warmup_size=[{width}, {height}]: {exc}") from exc
            self._log_decision(done.decision)
            for choice in done.backend_decisions:
                self.get_logger().info("\n".join(choice.table_lines()))
            self._warmup_seconds = done.seconds

        def _progress(self, line: str) -> None:
            if self.context.ok():  # after shutdown /rosout is gone: the exit line follows
                self.get_logger().info(line)

        def _log_ready(self, topics) -> None:
            extractor = self.pipeline.extractor
            if self._warmup_size is None:
                self.get_logger().warning(
                    f"subscribed to {', '.join(topics)} but not ready: the first image "
                    "decides variant auto / backend auto and sets up its size (seconds on a "
                    "new machine), and frames that arrive meanwhile are dropped; set "
                    "warmup_size:=[WIDTH, HEIGHT] to get ready before subscribing")
                return
            width, height = self._warmup_size
            self.get_logger().info(
                f"ready: {extractor.variant}, backend {extractor.backend}, warmed up at "
                f"{width}x{height} in {self._warmup_seconds:.1f} s; subscribed to "
                f"{', '.join(topics)}")

        def _stop(self) -> None:
            self.worker.pause()  # the frame in progress is published, the waiting one dropped
            if self._rig is not None:
                self._drain_sets()

        def _unload(self) -> None:
            self.worker.stop()
            self.pipeline = None  # the network goes with it (and the worker thread)

        # -- frames -----------------------------------------------------------------------
        def _on_image(self, msg, info) -> None:
            self.health.counters.add("received")
            lost = self._gaps.lost(info, msg)
            if lost:
                self.health.counters.add("lost_in_transport", lost)
            self.worker.put(msg)

        def _process(self, msg, received: float) -> None:
            try:
                result = self.pipeline.process(msg)
            except MalformedInput as exc:
                self.health.counters.add("malformed")
                self.health.warn(f"skipped a malformed image: {exc}")
                return
            self._log_decisions(result)
            self._features_pub.publish(result.message)
            latency_ms = (time.perf_counter() - received) * 1e3
            extract_ms = result.features.timings_ms["total"]
            self.health.latency.add(latency_ms)
            self._extract_ms.add(extract_ms)
            self._own_ms.add(latency_ms - extract_ms)
            self.health.counters.add("processed")
            self._publish_debug_image(self._debug_pub, result)

        # -- rig sets ---------------------------------------------------------------------

        def _process_set(self, frame_set, received: float) -> None:
            frames = list(frame_set.frames.values())
            try:
                result = self.pipeline.process_set([frame.item for frame in frames])
            except Exception as exc:  # the whole set failed (each camera's frame with it)
                if not self.context.ok():  # cut off by shutdown (see _frame_failed)
                    self._dropped_set(frame_set)
                    return
                for frame in frames:
                    self._cameras[frame.camera].counters.add("failed")
                self.health.failed(exc)
                return
            for frame, outcome in zip(frames, result.outcomes, strict=True):
                health = self._cameras[frame.camera]
                if isinstance(outcome, MalformedInput):
                    health.counters.add("malformed")
                    health.warn(f"{frame.camera}: skipped a malformed image: {outcome}")
                    continue
                self._log_decisions(outcome)
                self._features_pubs[frame.camera].publish(outcome.message)
                health.latency.add((time.monotonic() - frame.arrived) * 1e3)
                health.counters.add("processed")
                self._publish_debug_image(self._debug_pubs[frame.camera], outcome)
            if result.batch_sizes:
                self._batch_ms.add(result.total_ms)
                for size in result.batch_sizes:
                    self._batch_sizes.add(size)
                self.health.counters.add("batches", len(result.batch_sizes))
            self.health.latency.add((time.monotonic() - frame_set.opened) * 1e3)

        def _publish_debug_image(self, publisher, result) -> None:
            if self._publish_debug or publisher.get_subscription_count() > 0:
                canvas = draw_keypoints(result.image, result.features.keypoints)
                publisher.publish(numpy_to_image(canvas, "bgr8", result.header))

        def counted(self) -> dict[str, int]:
            return self._rig_counted({camera: health.counters for camera, health in
                                      (self._cameras.items() if self._rig else ())})

        def _camera_diagnostics(self):
            return {camera: health.report() for camera, health in self._cameras.items()}

        # -- parameters -------------------------------------------------------------------
        def _on_set_parameters(self, changes) -> SetParametersResult:
            reason = check_params(PARAMS, changes)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            values = {change.name: change.value for change in changes}
            selected = self._selected()
            if values.get("variant_selected", selected) != selected:
                return SetParametersResult(
                    successful=False, reason="variant_selected is read-only: it reports what "
                    f"variant auto chose (now {selected!r})")
            if self.pipeline is None:  # unconfigured: the next configure loads these values
                return SetParametersResult(successful=True)
            current = self.pipeline.settings
            wanted = current.updated(values)
            if wanted != current:
                try:
                    self.worker.call(lambda: self.pipeline.swap(wanted))
                except Exception as exc:  # any load failure: keep the running model
                    reason = f"kept {current.variant} ({current.weights or 'shipped'}): {exc}"
                    self.get_logger().warning(f"parameter change refused: {reason}")
                    return SetParametersResult(successful=False, reason=reason)
                self._log_extractor("switched to")
            if "descriptor_encoding" in values:
                self.pipeline.set_descriptor_encoding(values["descriptor_encoding"])
            if "publish_debug_image" in values:
                self._publish_debug = values["publish_debug_image"]
            return SetParametersResult(successful=True)

        def _after_set_parameters(self, changes) -> None:
            if all(change.name != "variant_selected" for change in changes):
                self._report_selected()

        # -- variant auto -----------------------------------------------------------------
        def _selected(self) -> str:
            decision = self.pipeline.decision if self.pipeline is not None else None
            return decision.variant if decision is not None else ""

        def _report_selected(self) -> None:
            """Bring variant_selected in line with the pipeline (worker and parameter
            threads both call this; the lock keeps the newest value last)."""
            with self._selected_lock:
                selected = self._selected()
                if self.get_parameter("variant_selected").value != selected:
                    self.set_parameters([Parameter("variant_selected", value=selected)])

        def _log_decisions(self, result) -> None:
            """Log what variant auto and backend auto chose on this frame, if anything."""
            self._log_decision(result.decision)
            if result.backend_decision is not None:
                self.get_logger().info("\n".join(result.backend_decision.table_lines()))

        def _log_decision(self, decision) -> None:
            """Log variant auto's choice (if any) and report it."""
            if decision is not None:
                log = self.get_logger().info if decision.met else self.get_logger().warning
                log("\n".join(decision.table_lines()))
                self._report_selected()
                self._log_extractor("variant auto: running")

        def _log_extractor(self, verb: str, timed_when: str = "on the next image") -> None:
            settings, extractor = self.pipeline.settings, self.pipeline.extractor
            fallback = (" (device auto: no CUDA GPU found, falling back to CPU)"
                        if settings.device == "auto" and extractor.device.type == "cpu" else "")
            pending = (f" until variant auto has timed the candidates {timed_when}"
                       if settings.variant == AUTO_VARIANT and self.pipeline.decision is None
                       else "")
            backend = ("auto (the fastest of torch and the installed engines, timed on the "
                       "first frame of each size)" if extractor.backend_auto
                       else extractor.backend)
            self.get_logger().info(
                f"{verb} {extractor.variant} (D={extractor.descriptor_dim}, weights "
                f"{extractor.weights_source}) on {extractor.device}{fallback}, backend "
                f"{backend}, max_keypoints {extractor.max_keypoints}{pending}")

        # -- diagnostics ------------------------------------------------------------------
        def _diagnostic_values(self):
            level, message, values = self.health.report()
            extractor, decision = self.pipeline.extractor, self.pipeline.decision
            if self._rig is None:
                extract_p50, extract_p99 = self._extract_ms.percentiles(50, 99)
                own_p50, own_p99 = self._own_ms.percentiles(50, 99)
                values.update(extract_p50_ms=extract_p50, extract_p99_ms=extract_p99,
                              own_overhead_p50_ms=own_p50, own_overhead_p99_ms=own_p99)
            else:  # latency_*: a set's first frame arrived -> its last features published
                batch_p50, batch_p99 = self._batch_ms.percentiles(50, 99)
                values.update(cameras=" ".join(self._rig),
                              batch_size_p50=self._batch_sizes.percentiles(50)[0],
                              batch_latency_p50_ms=batch_p50, batch_latency_p99_ms=batch_p99)
            values = {
                **values,
                "variant": extractor.variant,
                "descriptor_dim": extractor.descriptor_dim, "weights": extractor.weights_source,
                "device": str(extractor.device), "backend": extractor.backend,
                "max_keypoints": extractor.max_keypoints,
                "descriptor_encoding": self.pipeline.descriptor_encoding,
            }
            if extractor.kernel_fallback:
                values["kernel_fallback"] = extractor.kernel_fallback
                level = max(level, 1)
                message = ("backend triton fell back to torch" if message == "ok"
                           else f"{message}; backend triton fell back to torch")
            decisions = list(extractor.backend_decisions.values())  # the worker may add one
            if decisions:
                values["backend_auto"] = "; ".join(
                    f"{choice.label}: {choice.reason}" for choice in decisions)
            if decision is not None:
                values.update(auto_variant=decision.variant, auto_budget_ms=decision.budget_ms,
                              auto_budget_met=decision.met, auto_reason=decision.reason)
                if not decision.met:
                    level = max(level, 1)
                    message = (decision.reason if message == "ok"
                               else f"{message}; {decision.reason}")
            elif self.pipeline.settings.variant == AUTO_VARIANT:
                values["auto_variant"] = "pending (the next image times the candidates)"
            return level, message, values

    return ExtractorNode


def _warmup_size(value) -> tuple[int, int] | None:
    """warmup_size as (width, height), or None for [0, 0] (the first image); StartupError
    for anything else that is not two positive sizes."""
    size = tuple(int(v) for v in value)
    if size in ((0, 0), ()):
        return None
    if len(size) != 2 or min(size) < 1:
        raise StartupError(f"warmup_size={list(size)}: expected [WIDTH, HEIGHT] of the camera "
                           "images, or [0, 0] for the first image")
    return size


def _topic(camera: str, name: str) -> str:
    """A camera's own topic: ``<camera>/<name>``; the default camera ("") has ``name``."""
    return f"{camera}/{name}" if camera else name


def make_node(context=None, select=None, **kwargs):
    """An ExtractorNode in ``context`` (rclpy must be initialised); kwargs go to rclpy Node.

    ``select`` replaces :func:`clidd_ros.variant_select.select_variant` for ``variant: auto``
    (tests inject fake timings with it).
    """
    return build_node(_node_class(), context, {"select": select}, **kwargs)


def main(args=None) -> int:
    return run_node(args, "clidd-extractor", HELP, make_node)


if __name__ == "__main__":
    raise SystemExit(main())
