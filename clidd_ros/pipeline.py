"""ROS-free per-frame logic shared by the nodes and ``clidd-bag process``.

Messages are duck-typed (rclpy or rosbags classes; msg_adapters converts both), so this module
never imports rclpy:

* :class:`ExtractorSettings` - the extractor parameters in their ROS form (``weights: ""`` =
  shipped, ``score_threshold: -.inf`` = none, ``max_image_size: 0`` = no cap, ``variant:
  auto`` = chosen from ``target_fps`` / ``latency_budget_ms``), validated and turned into an
  :class:`~clidd_ros.extractor.Extractor`;
* :class:`FeaturePipeline` - image message -> extractor input -> Features -> features
  PointCloud2, with an extractor that can be replaced atomically while frames flow, and
  ``variant: auto`` resolved at the first image's size;
  ``process_set`` extracts the images of one camera-rig set in one batch (:mod:`clidd_ros.rig`);
* :class:`MatchSettings`, :class:`FrameMatcher` - features message pairs -> matches message,
  refusing incompatible descriptors with one warning per change;
* :class:`SequentialPairs` and :class:`ApproximateSync` - which features messages to pair;
* :func:`draw_keypoints`, :func:`draw_matches` - debug images.
"""
from __future__ import annotations

import functools
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from msg_adapters import (
    AdapterError,
    FeaturesMessage,
    features_to_cdr,
    features_to_pointcloud2,
    image_msg_to_extractor_input,
    matches_to_pointcloud2,
    pointcloud2_to_features,
)

from .backends import BACKENDS
from .engines.auto import BackendDecision
from .extractor import Extractor, Features, network_size
from .matching import METHODS, match
from .model.config import VARIANTS
from .model.weights import load_manifest
from .rig import BatchInput, batch_input, extract_batch
from .variant_select import PAPER_ORDER, Decision, select_variant, timing_image

AUTO_VARIANT = "auto"  # the variant chosen by clidd_ros.variant_select on the first image
DEVICES = ("auto", "cpu", "cuda")
DESCRIPTOR_ENCODINGS = ("float32", "int8")
WEIGHTS_SHIPPED = ""
WARM_UP_SIDE = 64


class MalformedInput(ValueError):
    """An input message that cannot be processed (bad encoding, size, layout): skip it."""


def stamp_seconds(header) -> float:
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


@dataclass(frozen=True)
class ExtractorSettings:
    """Everything that defines an Extractor, in the node parameters' conventions."""

    variant: str = "A48"
    weights: str = WEIGHTS_SHIPPED
    device: str = "auto"
    backend: str = "auto"
    max_keypoints: int = 1024
    nms_radius: int = 2
    score_threshold: float = float("-inf")
    max_image_size: int = 0
    subpixel: bool = True
    target_fps: float = 0.0  # variant auto: budget 1000 / target_fps ms; 0 = unset
    latency_budget_ms: float = 0.0  # variant auto: wins over target_fps when > 0

    def problem(self) -> str | None:
        """Why these settings cannot work (checked before anything is loaded), or None."""
        if self.variant not in VARIANTS and self.variant != AUTO_VARIANT:
            return (f"variant {self.variant!r} is unknown; choose {AUTO_VARIANT} or one of "
                    f"{', '.join(VARIANTS)}")
        if not (self.target_fps >= 0 and self.latency_budget_ms >= 0):
            return (f"target_fps and latency_budget_ms must be >= 0 (0 = unset), got "
                    f"{self.target_fps} and {self.latency_budget_ms}")
        if self.variant == AUTO_VARIANT and not (self.target_fps > 0
                                                 or self.latency_budget_ms > 0):
            return f"variant {AUTO_VARIANT!r} needs target_fps > 0 or latency_budget_ms > 0"
        if self.variant == AUTO_VARIANT and self.weights not in (WEIGHTS_SHIPPED, "random"):
            return (f"variant {AUTO_VARIANT!r} needs the shipped or random weights; a weights "
                    f"file ({self.weights}) fixes the variant")
        if self.device not in DEVICES and not self.device.startswith("cuda:"):
            return f"device {self.device!r} is not one of auto, cpu, cuda, cuda:N"
        if self.backend not in BACKENDS:
            return f"backend {self.backend!r} is not one of {', '.join(BACKENDS)}"
        if self.max_keypoints < 1:
            return f"max_keypoints must be >= 1, got {self.max_keypoints}"
        if self.nms_radius < 0:
            return f"nms_radius must be >= 0, got {self.nms_radius}"
        if math.isnan(self.score_threshold) or self.score_threshold == math.inf:
            return f"score_threshold must be finite or -.inf (none), got {self.score_threshold}"
        if 0 < self.max_image_size < 32:
            return f"max_image_size must be 0 (no cap) or >= 32, got {self.max_image_size}"
        return None

    def build(self) -> Extractor:
        """A ready Extractor; ValueError for bad settings, WeightsError / RuntimeError from
        loading (missing or corrupt weights, CUDA unavailable)."""
        reason = self.problem()
        if reason:
            raise ValueError(reason)
        return Extractor(
            variant=self.variant,
            weights=self.weights or None,
            device=self.device,
            backend=self.backend,
            max_keypoints=self.max_keypoints,
            nms_radius=self.nms_radius,
            score_threshold=(self.score_threshold if math.isfinite(self.score_threshold)
                             else None),
            max_image_size=self.max_image_size or None,
            subpixel=self.subpixel,
        )

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> ExtractorSettings:
        """Settings from a parameter mapping; keys that are not settings are ignored."""
        names = cls.__dataclass_fields__
        return cls(**{key: value for key, value in values.items() if key in names})

    def updated(self, values: dict[str, Any]) -> ExtractorSettings:
        names = self.__dataclass_fields__
        return replace(self, **{key: value for key, value in values.items() if key in names})


@dataclass
class FrameResult:
    """One processed image."""

    header: Any
    image: np.ndarray  # the extractor input (for debug drawing)
    features: Features
    message: Any  # the features PointCloud2, or its CDR bytes (FeaturePipeline serialized)
    variant: str
    decision: Decision | None = None  # variant auto: the choice made on this frame
    backend_decision: BackendDecision | None = None  # backend auto (CPU): chosen on this frame


class FeaturePipeline:
    """Image messages -> features messages with a swappable extractor.

    ``swap`` builds the new extractor before replacing the reference, so a failed load leaves
    the running one untouched and a frame in flight finishes on the extractor it started with.

    Settings with ``variant: auto`` run the fastest variant (``PAPER_ORDER[0]``) until the
    next image: ``process`` then calls ``select`` (default
    :func:`~clidd_ros.variant_select.select_variant`, which blocks up to ~10 s on the
    caller's thread; tests pass one with fake timings) at that image's size, swaps the chosen
    variant in and returns the decision with that frame; ``decision`` keeps it until the next
    ``swap``.

    ``warm_up`` makes those choices and the first extraction at a given size before any
    image comes (a node about to subscribe). ``progress`` gets the selection's progress
    lines; ``interrupted`` (e.g. a node's context shut down) ends a selection in progress
    with :class:`~clidd_ros.variant_select.TimingInterrupted`.

    ``serialized=True`` returns each features message as its CDR bytes (what a publisher
    sends as is), ``features_cls`` (rosbags classes for bags) the message of that class.
    """

    def __init__(self, settings: ExtractorSettings, descriptor_encoding: str = "float32",
                 features_cls=None, select=None, serialized: bool = False,
                 progress=None, interrupted=None):
        if descriptor_encoding not in DESCRIPTOR_ENCODINGS:
            raise ValueError(f"descriptor_encoding must be one of {DESCRIPTOR_ENCODINGS}, "
                             f"got {descriptor_encoding!r}")
        self.descriptor_encoding = descriptor_encoding
        self._features_cls = features_cls
        self._serialized = serialized
        self._select = select or select_variant
        self._progress = progress
        self._interrupted = interrupted
        self._lock = threading.Lock()
        self._state: tuple[ExtractorSettings, Extractor, Decision | None] = (
            settings, self._load(settings), None)

    @staticmethod
    def _load(settings: ExtractorSettings, variant: str = PAPER_ORDER[0]) -> Extractor:
        """Build (``variant`` where the settings say auto) and run once on a blank image, so
        the first real frame pays no lazy set-up."""
        reason = settings.problem()
        if reason:
            raise ValueError(reason)
        if settings.variant == AUTO_VARIANT:
            settings = replace(settings, variant=variant)
        extractor = settings.build()
        extractor.warm_up(WARM_UP_SIDE)
        return extractor

    @property
    def settings(self) -> ExtractorSettings:
        return self._state[0]

    @property
    def extractor(self) -> Extractor:
        return self._state[1]

    @property
    def decision(self) -> Decision | None:
        """The ``variant: auto`` decision for the current settings; None before the first
        image after they were set, or when the variant is not auto."""
        return self._state[2]

    def swap(self, settings: ExtractorSettings) -> Extractor:
        """Load ``settings`` aside and switch to them; on any error nothing changes."""
        with self._lock:
            self._state = (settings, self._load(settings), None)
            return self._state[1]

    def _resolve_auto(self, state, image_size: tuple[int, int]
                      ) -> tuple[Extractor, Decision | None]:
        """Choose the variant at ``image_size`` and swap it in, unless a ``swap`` came
        meanwhile (the newer settings win; their own selection waits for the next image)."""
        settings, extractor, _ = state
        decision = self._select(
            target_fps=settings.target_fps, latency_budget_ms=settings.latency_budget_ms,
            device=str(extractor.device), backend=extractor.backend, image_size=image_size,
            max_image_size=settings.max_image_size, max_keypoints=settings.max_keypoints,
            nms_radius=settings.nms_radius,
            # random weights load for every variant; shipped ones only where shipped
            candidates=list(VARIANTS) if settings.weights == "random" else None,
            progress=self._progress, interrupted=self._interrupted)
        if decision.variant != extractor.variant:
            extractor = self._load(settings, decision.variant)
        with self._lock:
            if self._state is not state:
                return self._state[1], None
            self._state = (settings, extractor, decision)
        return extractor, decision

    def warm_up(self, image_size: tuple[int, int], images: int = 1) -> WarmUp:
        """Get ready for images of ``image_size`` (height, width) before they come: the
        variant auto choice (when pending), backend auto's choice, and one extraction each of
        a textured gray and RGB image, ``images`` of each in one batch (a camera rig), so the
        first frames of that size cost what every frame costs. ValueError for a size the
        network cannot take."""
        started = time.perf_counter()
        state = self._state
        settings, extractor, decision = state
        network_size(*image_size, settings.max_image_size or None)
        made = None
        if settings.variant == AUTO_VARIANT and decision is None:
            extractor, made = self._resolve_auto(state, image_size)
        decided = len(extractor.backend_decisions)
        rgb = timing_image(image_size)
        for image in (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), rgb):
            if images == 1:
                extractor(image)
            else:
                extract_batch(extractor, [batch_input(extractor, image)] * images)
        return WarmUp(made, list(extractor.backend_decisions.values())[decided:],
                      time.perf_counter() - started)

    def set_descriptor_encoding(self, encoding: str) -> None:
        if encoding not in DESCRIPTOR_ENCODINGS:
            raise ValueError(f"descriptor_encoding must be one of {DESCRIPTOR_ENCODINGS}")
        self.descriptor_encoding = encoding

    def process(self, image_msg) -> FrameResult:
        """Extract features from an Image or CompressedImage message.

        MalformedInput for a message that cannot be converted or is too small; any other
        exception (e.g. CUDA out of memory) is a failure of this frame only.
        """
        state = self._state  # one consistent (settings, extractor, decision) for this frame
        settings, extractor, decision = state
        try:
            image = image_msg_to_extractor_input(image_msg)
        except AdapterError as exc:
            raise MalformedInput(str(exc)) from exc
        made = None
        if settings.variant == AUTO_VARIANT and decision is None:
            try:  # an image too small for the network says nothing about the camera's size
                network_size(*image.shape[:2], settings.max_image_size or None)
            except ValueError as exc:
                raise MalformedInput(str(exc)) from exc
            extractor, made = self._resolve_auto(state, image.shape[:2])
        decided = len(extractor.backend_decisions)
        try:
            features = extractor(image)
        except ValueError as exc:  # the extractor's checks: size, dtype, layout
            raise MalformedInput(str(exc)) from exc
        return FrameResult(image_msg.header, image, features,
                           self._pack(features, image_msg.header, extractor.variant),
                           extractor.variant, made, _new_decision(extractor, decided))

    def _pack(self, features: Features, header, variant: str):
        packed = (features.keypoints, features.scores, features.descriptors, header, variant)
        if self._serialized:
            return features_to_cdr(*packed, encoding=self.descriptor_encoding)
        return features_to_pointcloud2(*packed, encoding=self.descriptor_encoding,
                                       msg_cls=self._features_cls)

    def process_set(self, image_msgs) -> SetResult:
        """Extract features from the images of one rig set in one batched forward pass per
        image size (:func:`clidd_ros.rig.extract_batch`); each result equals what
        :meth:`process` gives for that image alone (to float tolerance).

        Per image: a FrameResult, or the MalformedInput that image raised (the others are
        still extracted). ``variant: auto`` chooses at the first good image's size, and the
        decision comes with that image's result. Any other exception is a failure of the
        whole set.
        """
        state = self._state
        settings, extractor, decision = state
        outcomes: list[FrameResult | MalformedInput | None] = [None] * len(image_msgs)
        images: dict[int, np.ndarray] = {}
        for index, msg in enumerate(image_msgs):
            try:
                images[index] = image_msg_to_extractor_input(msg)
            except AdapterError as exc:
                outcomes[index] = MalformedInput(str(exc))
        made = None
        if settings.variant == AUTO_VARIANT and decision is None:
            for image in images.values():  # the first image the network can take
                try:
                    network_size(*image.shape[:2], settings.max_image_size or None)
                except ValueError:
                    continue
                extractor, made = self._resolve_auto(state, image.shape[:2])
                break
        inputs: dict[int, BatchInput] = {}
        for index, image in images.items():
            try:
                inputs[index] = batch_input(extractor, image)
            except ValueError as exc:  # the extractor's checks: size, dtype, layout
                outcomes[index] = MalformedInput(str(exc))
        decided = len(extractor.backend_decisions)
        batch = extract_batch(extractor, list(inputs.values()))
        backend_made = _new_decision(extractor, decided)
        for k, (index, features) in enumerate(zip(inputs, batch.features, strict=True)):
            header = image_msgs[index].header
            first = k == 0
            outcomes[index] = FrameResult(header, images[index], features,
                                          self._pack(features, header, extractor.variant),
                                          extractor.variant, made if first else None,
                                          backend_made if first else None)
        return SetResult(outcomes, batch.batch_sizes, batch.total_ms)


def _new_decision(extractor: Extractor, decided: int) -> BackendDecision | None:
    """The backend-auto choice the last call made (the extractor had ``decided`` before)."""
    if len(extractor.backend_decisions) > decided:
        return list(extractor.backend_decisions.values())[-1]
    return None


@dataclass
class WarmUp:
    """What FeaturePipeline.warm_up decided, and how long it took."""

    decision: Decision | None  # variant auto's choice, when it was pending
    backend_decisions: list[BackendDecision]  # backend auto's new choices
    seconds: float


@dataclass
class SetResult:
    """One processed rig set (FeaturePipeline.process_set)."""

    outcomes: list  # per image in input order: FrameResult, or the MalformedInput it raised
    batch_sizes: list[int]  # images per forward pass (one pass per image size)
    total_ms: float  # the whole set's extraction time (0 when no image was good)


AUTO_METHOD = "auto"


@dataclass(frozen=True)
class MatchSettings:
    """How two frames' features are matched (:func:`clidd_ros.matching.match`).

    ``method: auto`` (the default) takes, per variant, the settings measured for its shipped
    weights on real pairs: the manifest's ``matcher`` entry (``clidd-train record --matchers``,
    chosen by :func:`clidd_ros.evaluation.matchers.choose_settings`); the temperature,
    threshold and ratio given here then serve only a variant without that entry, which is
    matched by dual-softmax with them. Any other method uses exactly the values given."""

    method: str = AUTO_METHOD
    temperature: float = 20.0
    threshold: float = 0.01
    ratio: float = 0.0  # Lowe ratio for mnn; 0 disables

    def problem(self, allow_auto: bool = True) -> str | None:
        methods = (*METHODS, AUTO_METHOD) if allow_auto else METHODS
        if self.method not in methods:
            return f"method {self.method!r} is not one of {', '.join(methods)}"
        if not self.temperature > 0:
            return f"temperature must be > 0, got {self.temperature}"
        if not 0.0 <= self.ratio <= 1.0:
            return f"ratio must be in [0, 1] (0 disables), got {self.ratio}"
        return None

    def updated(self, values: dict[str, Any]) -> MatchSettings:
        names = self.__dataclass_fields__
        return replace(self, **{key: value for key, value in values.items() if key in names})

    def resolved(self, variant: str) -> MatchSettings:
        """The settings that match ``variant``'s features (``auto`` looked up, see above)."""
        if self.method != AUTO_METHOD:
            return self
        measured = _measured_matchers().get(variant)
        return measured if measured is not None else replace(self, method="dual_softmax")

    def describe(self) -> str:
        if self.method == "mnn":
            words = [f"threshold {self.threshold:g}" if self.threshold > 0 else "",
                     f"ratio {self.ratio:g}" if self.ratio else ""]
        else:
            words = [f"temperature {self.temperature:g}", f"threshold {self.threshold:g}"]
        return " ".join([self.method, *filter(None, words)])

    def match(self, descriptors0, descriptors1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(idx0, idx1, confidence) of two descriptor sets; ``auto`` must be resolved first."""
        if self.method == AUTO_METHOD:
            raise ValueError("method auto is resolved per variant first (MatchSettings.resolved)")
        return match(descriptors0, descriptors1, method=self.method,
                     temperature=self.temperature, threshold=self.threshold,
                     ratio=self.ratio or None)


@functools.lru_cache(maxsize=1)
def _measured_matchers() -> dict[str, MatchSettings]:
    """{variant: measured MatchSettings} from the shipped manifest, read once per process."""
    measured = {}
    for variant, entry in load_manifest().get("variants", {}).items():
        settings = entry.get("matcher", {}).get("settings")
        if settings:
            measured[variant] = MatchSettings(**settings)
    return measured


def decode_features(msg) -> FeaturesMessage:
    """A features PointCloud2 -> FeaturesMessage; MalformedInput when it does not decode."""
    try:
        return pointcloud2_to_features(msg)
    except AdapterError as exc:
        raise MalformedInput(str(exc)) from exc


@dataclass
class MatchResult:
    frame0: FeaturesMessage
    frame1: FeaturesMessage
    idx0: np.ndarray
    idx1: np.ndarray
    confidence: np.ndarray
    message: Any
    match_ms: float


@dataclass
class Incompatible:
    """Two frames that cannot be matched; ``warn`` is True once per change of the reason."""

    reason: str
    warn: bool


class FrameMatcher:
    """Matches FeaturesMessage pairs; refuses different variants or descriptor dimensions."""

    def __init__(self, settings: MatchSettings, matches_cls=None):
        reason = settings.problem()
        if reason:
            raise ValueError(reason)
        self.settings = settings
        self._matches_cls = matches_cls
        self._last_refusal: str | None = None
        self.last_used: MatchSettings | None = None  # the settings that matched the last pair

    def match(self, frame0: FeaturesMessage, frame1: FeaturesMessage) -> MatchResult | Incompatible:
        reason = _incompatibility(frame0, frame1)
        if reason is not None:
            warn = reason != self._last_refusal
            self._last_refusal = reason
            return Incompatible(reason, warn)
        self._last_refusal = None
        settings = self.settings.resolved(frame0.variant)
        self.last_used = settings
        start = time.perf_counter()
        idx0, idx1, confidence = settings.match(frame0.descriptors, frame1.descriptors)
        match_ms = (time.perf_counter() - start) * 1e3
        message = matches_to_pointcloud2(
            frame0.keypoints[idx0], frame1.keypoints[idx1], confidence, idx0, idx1,
            frame0.header, frame1.header, msg_cls=self._matches_cls)
        return MatchResult(frame0, frame1, idx0, idx1, confidence, message, match_ms)


def _incompatibility(frame0: FeaturesMessage, frame1: FeaturesMessage) -> str | None:
    dim0, dim1 = frame0.descriptors.shape[1], frame1.descriptors.shape[1]
    if dim0 != dim1:
        return (f"descriptor dimensions differ: {frame0.variant} gives {dim0}, "
                f"{frame1.variant} gives {dim1}; not matching these frames")
    if frame0.variant != frame1.variant:
        return (f"descriptors come from different variants ({frame0.variant} vs "
                f"{frame1.variant}); not matching these frames")
    return None


class SequentialPairs:
    """Pairs each frame with the previous one of the same source (a camera of a rig, or the
    frame_id of a topic that several cameras publish to). It keeps the newest frame of at most
    ``max_sources`` sources, forgetting the one heard from longest ago."""

    def __init__(self, max_sources: int = 64):
        self._previous: dict[str, FeaturesMessage] = {}
        self._max_sources = max_sources

    @property
    def sources(self) -> list[str]:
        return list(self._previous)

    def push(self, frame: FeaturesMessage, source: str = "") -> tuple[FeaturesMessage,
                                                                   FeaturesMessage] | None:
        previous = self._previous.pop(source, None)
        self._previous[source] = frame  # the last heard goes last
        if len(self._previous) > self._max_sources:
            del self._previous[next(iter(self._previous))]
        return None if previous is None else (previous, frame)


@dataclass
class ApproximateSync:
    """Approximate time synchronisation of two streams (stereo, two cameras).

    A new item is paired with the other stream's queued item nearest in time if within
    ``slop`` seconds; the pair and everything older on both sides leave the queues. Items
    that can no longer be paired (older than the other stream's newest minus slop) are
    discarded and counted in ``unpaired``. Queues hold at most ``queue_size`` items.
    """

    slop: float = 0.05
    queue_size: int = 10
    unpaired: int = 0
    _queues: tuple[deque, deque] = field(default_factory=lambda: (deque(), deque()))
    _newest: list = field(default_factory=lambda: [-math.inf, -math.inf])

    def add(self, side: int, stamp: float, item) -> tuple[Any, Any] | None:
        """Add ``item`` of stream ``side`` (0 or 1); a (item0, item1) pair when one forms."""
        other = 1 - side
        self._newest[side] = max(self._newest[side], stamp)
        self._prune(other, self._newest[side] - self.slop)
        queue = self._queues[other]
        best = min(range(len(queue)), key=lambda i: abs(queue[i][0] - stamp), default=None)
        if best is not None and abs(queue[best][0] - stamp) <= self.slop:
            partner = queue[best][1]
            for _ in range(best + 1):
                queue.popleft()
            self.unpaired += best
            self._prune(side, stamp)
            return (item, partner) if side == 0 else (partner, item)
        own = self._queues[side]
        own.append((stamp, item))
        if len(own) > self.queue_size:
            own.popleft()
            self.unpaired += 1
        return None

    def drain(self) -> int:
        """Empty both queues (at stop: these items will never be paired); how many there were."""
        count = sum(len(queue) for queue in self._queues)
        for queue in self._queues:
            queue.clear()
        self.unpaired += count
        return count

    def _prune(self, side: int, before: float) -> None:
        queue = self._queues[side]
        while queue and queue[0][0] < before:
            queue.popleft()
            self.unpaired += 1


def to_bgr8(image: np.ndarray) -> np.ndarray:
    """An extractor input (gray uint8/uint16/float32 or RGB uint8) as a BGR uint8 image."""
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if image.dtype == np.uint16:
        gray = (image >> 8).astype(np.uint8)
    elif image.dtype == np.uint8:
        gray = image
    else:
        gray = (np.clip(np.nan_to_num(image), 0.0, 1.0) * 255.0).astype(np.uint8)
    return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)


def draw_keypoints(image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    canvas = to_bgr8(image).copy()
    for x, y in np.round(keypoints).astype(int):
        cv2.circle(canvas, (int(x), int(y)), 2, (0, 255, 0), 1, cv2.LINE_AA)
    return canvas


INLIER_BGR = (0, 200, 0)
OUTLIER_BGR = (0, 0, 230)
UNCHECKED_BGR = (0, 215, 255)  # too few matches to fit a fundamental matrix


def match_inliers(points0: np.ndarray, points1: np.ndarray) -> np.ndarray | None:
    """Inlier mask of a fundamental matrix fitted by USAC_MAGSAC at 1 px (epipolar
    consistency: right for any rigid scene); None with fewer than 8 matches or no fit."""
    if len(points0) < 8:
        return None
    _, mask = cv2.findFundamentalMat(np.float32(points0), np.float32(points1), cv2.USAC_MAGSAC,
                                     1.0, 0.999, 1000)
    return None if mask is None else mask.ravel().astype(bool)


def draw_matches(image0: np.ndarray, image1: np.ndarray, points0: np.ndarray,
                 points1: np.ndarray, max_lines: int = 150, *,
                 inliers: np.ndarray | None = None) -> np.ndarray:
    """The two images side by side (image0 left) with a line per match: inliers green,
    outliers red, yellow when fewer than 8 matches leave nothing to check against.

    ``inliers``: a boolean mask per match; None fits a fundamental matrix
    (:func:`match_inliers`). Past ``max_lines`` matches an evenly spaced subset is drawn; a
    caption on the top left gives the counts of all matches. Returns BGR uint8 of
    height max(h0, h1) and width w0 + w1.
    """
    points0, points1 = np.asarray(points0, np.float32), np.asarray(points1, np.float32)
    if inliers is None:
        inliers = match_inliers(points0, points1)
    left, right = to_bgr8(image0), to_bgr8(image1)
    height = max(left.shape[0], right.shape[0])
    canvas = np.zeros((height, left.shape[1] + right.shape[1], 3), np.uint8)
    canvas[:left.shape[0], :left.shape[1]] = left
    canvas[:right.shape[0], left.shape[1]:] = right
    shown = np.linspace(0, len(points0) - 1, min(len(points0), max_lines)).round().astype(int)
    offset = np.array([left.shape[1], 0], np.float32)
    for index in shown:
        colour = (UNCHECKED_BGR if inliers is None else
                  INLIER_BGR if inliers[index] else OUTLIER_BGR)
        a = tuple(int(v) for v in np.round(points0[index]))
        b = tuple(int(v) for v in np.round(points1[index] + offset))
        cv2.line(canvas, a, b, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, a, 3, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, b, 3, colour, 1, cv2.LINE_AA)
    caption = f"{len(points0)} matches"
    if inliers is not None:
        caption += f", {int(inliers.sum())} inliers (green), {int((~inliers).sum())} outliers (red)"
    if len(shown) < len(points0):
        caption += f"; {len(shown)} drawn"
    scale = max(0.4, height / 800)
    (width, text_height), _ = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(canvas, (0, 0), (width + 8, text_height + 10), (0, 0, 0), cv2.FILLED)
    cv2.putText(canvas, caption, (4, text_height + 4), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (255, 255, 255), 1, cv2.LINE_AA)
    return canvas
