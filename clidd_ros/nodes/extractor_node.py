"""clidd extractor node: sensor_msgs/Image (or CompressedImage) -> features PointCloud2.

Thin rclpy glue over :class:`clidd_ros.pipeline.FeaturePipeline`. Subscription callbacks only
hand the message to a :class:`~clidd_ros.nodes.common.NewestWorker`, which extracts on its own
thread: when images come faster than they can be processed the newest wins and the ones it
replaced are counted as dropped, so latency never builds up.
"""
from __future__ import annotations

import time

from ..model.config import VARIANTS
from ..pipeline import (
    BACKENDS,
    DESCRIPTOR_ENCODINGS,
    ExtractorSettings,
    FeaturePipeline,
    MalformedInput,
    draw_keypoints,
)
from .common import (
    DIAGNOSTICS_PARAMS,
    QOS_PARAMS,
    Diagnostics,
    Health,
    NewestWorker,
    Param,
    SequenceGaps,
    StartupError,
    check_params,
    declare_params,
    qos_profile,
    run_node,
    usage,
)

NODE_NAME = "clidd_extractor"
SUMMARY = ("CLIDD keypoints and descriptors for every image on `image` (or `image/compressed`), "
           "published as a PointCloud2 on `features`.")
TOPICS = (
    "sub  image                   sensor_msgs/Image            (transport: raw)",
    "sub  image/compressed        sensor_msgs/CompressedImage  (transport: compressed)",
    "pub  features                sensor_msgs/PointCloud2      (msg_adapters layout)",
    "pub  features/debug_image    sensor_msgs/Image bgr8       (when enabled or subscribed)",
    "pub  /diagnostics            diagnostic_msgs/DiagnosticArray",
)


PARAMS = (
    Param("transport", "raw", "Input: `image` (raw sensor_msgs/Image) or `image/compressed`.",
          choices=("raw", "compressed"), read_only=True),
    Param("variant", "A48", "CLIDD variant; changing it loads the new network aside and swaps "
          "it in (descriptor dimension 48, 64 or 128).", choices=tuple(VARIANTS)),
    Param("weights", "", "Weights: empty = the shipped weights of the variant (sha256-checked), "
          "'random' = random init (tests only), or a path to a .pt/.pth state dict."),
    Param("device", "auto", "auto (CUDA if present, else CPU, logged), cpu, cuda or cuda:N."),
    Param("backend", "auto", "Description kernel; triton needs CUDA, auto picks it there.",
          choices=BACKENDS),
    Param("max_keypoints", 1024, "Most keypoints per image (top scores after NMS).",
          int_range=(1, 65536)),
    Param("nms_radius", 2, "Non-maximum suppression radius in network pixels.",
          int_range=(0, 16)),
    Param("score_threshold", float("-inf"), "Minimum detection logit; -.inf keeps the "
          "max_keypoints best whatever their score."),
    Param("max_image_size", 0, "Longer side the network runs at (input resized down); 0 = "
          "the input size.", int_range=(0, 16384)),
    Param("subpixel", False, "Refine keypoints by a soft-argmax over the NMS window (sub-pixel "
          "positions; off reproduces the authors' integer-pixel keypoints)."),
    Param("descriptor_encoding", "float32", "Descriptors on `features`: float32, or int8 "
          "(round(127 v), 4x smaller).", choices=DESCRIPTOR_ENCODINGS),
    Param("publish_debug_image", False, "Always publish `features/debug_image`; when false it "
          "is published only while someone subscribes to it."),
    *QOS_PARAMS,
    *DIAGNOSTICS_PARAMS,
)

HELP = usage("clidd-extractor", SUMMARY, PARAMS, TOPICS)


def _node_class():
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.node import Node
    from sensor_msgs.msg import CompressedImage, Image, PointCloud2

    from msg_adapters import numpy_to_image

    class ExtractorNode(Node):
        """The extractor node (see the module docstring)."""

        def __init__(self, context=None, **kwargs):
            super().__init__(NODE_NAME, context=context, **kwargs)
            values = declare_params(self, PARAMS)
            settings = ExtractorSettings.from_mapping(values)
            try:
                self.pipeline = FeaturePipeline(settings, values["descriptor_encoding"])
            except (ValueError, RuntimeError) as exc:  # WeightsError is a RuntimeError
                raise StartupError(str(exc)) from exc
            self._log_extractor("started with")
            self._publish_debug = values["publish_debug_image"]
            self.health = Health(self.get_logger(), ("received", "processed",
                                                     "lost_in_transport", "malformed"),
                                 warn_on=("malformed",))
            self._gaps = SequenceGaps()

            self._features_pub = self.create_publisher(PointCloud2, "features", 10)
            self._debug_pub = self.create_publisher(Image, "features/debug_image", 1)
            self.worker = NewestWorker(self._process, self.health.dropped, self.health.failed,
                                       name="clidd-extractor")
            compressed = values["transport"] == "compressed"
            self._subscription = self.create_subscription(
                CompressedImage if compressed else Image,
                "image/compressed" if compressed else "image", self._on_image,
                qos_profile(values["qos_depth"], values["qos_reliability"]),
                callback_group=MutuallyExclusiveCallbackGroup())
            self.diagnostics = Diagnostics(
                self, "extractor", lambda: str(self.pipeline.extractor.device),
                self._diagnostic_values, values["diagnostics_period"], rate_key="processed")
            self.add_on_set_parameters_callback(self._on_set_parameters)

        # -- frames -----------------------------------------------------------------------
        def _on_image(self, msg, info) -> None:
            self.health.counters.add("received")
            lost = self._gaps.lost(info)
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
            self._features_pub.publish(result.message)
            self.health.latency.add((time.perf_counter() - received) * 1e3)
            self.health.counters.add("processed")
            if self._publish_debug or self._debug_pub.get_subscription_count() > 0:
                canvas = draw_keypoints(result.image, result.features.keypoints)
                self._debug_pub.publish(numpy_to_image(canvas, "bgr8", result.header))

        # -- parameters -------------------------------------------------------------------
        def _on_set_parameters(self, changes) -> SetParametersResult:
            reason = check_params(PARAMS, changes)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            values = {change.name: change.value for change in changes}
            current = self.pipeline.settings
            wanted = current.updated(values)
            if wanted != current:
                try:
                    self.pipeline.swap(wanted)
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

        def _log_extractor(self, verb: str) -> None:
            settings, extractor = self.pipeline.settings, self.pipeline.extractor
            fallback = (" (device auto: no CUDA GPU found, falling back to CPU)"
                        if settings.device == "auto" and extractor.device.type == "cpu" else "")
            self.get_logger().info(
                f"{verb} {extractor.variant} (D={extractor.descriptor_dim}, weights "
                f"{extractor.weights_source}) on {extractor.device}{fallback}, backend "
                f"{extractor.backend}, max_keypoints {extractor.max_keypoints}")

        # -- diagnostics ------------------------------------------------------------------
        def _diagnostic_values(self):
            level, message, values = self.health.report()
            extractor = self.pipeline.extractor
            return level, message, {
                **values, "variant": extractor.variant,
                "descriptor_dim": extractor.descriptor_dim, "weights": extractor.weights_source,
                "device": str(extractor.device), "backend": extractor.backend,
                "max_keypoints": extractor.max_keypoints,
                "descriptor_encoding": self.pipeline.descriptor_encoding,
            }

        def close(self) -> None:
            """Stop the worker (the frame in progress finishes)."""
            self.worker.stop()

    return ExtractorNode


def make_node(context=None, **kwargs):
    """An ExtractorNode in ``context`` (rclpy must be initialised); kwargs go to rclpy Node."""
    return _node_class()(context=context, **kwargs)


def main(args=None) -> int:
    return run_node(args, "clidd-extractor", HELP, make_node)


if __name__ == "__main__":
    raise SystemExit(main())
