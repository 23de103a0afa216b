"""VO evaluation: the monocular VO front end (clidd_ros.vo) fed by each feature method, and the
stereo VO (clidd_ros.stereo_vo) on a rendered stereo bag.

Every method (CLIDD variants, ORB) detects on every frame, matches consecutive frames by
mutual nearest neighbours (the evaluation protocol of clidd_ros.evaluation.methods), and its
matches go through the same path as the vo node: a matches PointCloud2 (msg_adapters layout)
and CameraInfo into :func:`clidd_ros.vo.odometry_records`.

* Bags with ground truth (geometry_msgs/PoseStamped world-from-camera, as bags/textured_room):
  per-pair rotation error and translation-direction error (median, 90th percentile), failures,
  inliers; a trajectory plot (PNG, top view, step lengths from the ground truth).
* Image sequences without ground truth (../shared/data/sequences/*: images + intrinsics.yaml):
  inliers, inlier ratio, failures.
* ``--stereo``: rig bags (bags/stereo_room) through the nodes' own objects (batched rig
  extraction, dual-softmax matching, StereoMatchesOdometry): the same errors plus each step's
  length error in % of the true length, with the monocular VO on the same matches beside it.

:func:`run` evaluates what `clidd-eval vo` asks for.
"""
from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from msg_adapters import image_to_numpy, matches_to_pointcloud2, to_extractor_input

from ..bagio import BagError, BagReader
from ..bagio import messages as m
from ..model.config import VARIANTS
from ..model.weights import load_manifest, shipped_path
from ..render import quaternion_to_rotation
from ..stereo_vo import StereoMatchesOdometry, step_length_error_percent
from ..vo import (
    BODY_FROM_OPTICAL,
    GroundTruthScale,
    MatchesOdometry,
    OdometryRecord,
    VOSettings,
    direction_error_deg,
    make_pose,
    odometry_records,
    rotation_error_deg,
    rotation_vector,
)

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BAG = REPO / "bags" / "textured_room"
DEFAULT_SEQUENCES = REPO.parent / "shared" / "data" / "sequences"
DEFAULT_METHODS = ("A48", "M64", "U128", "ORB")
DEFAULT_STEREO_BAG = REPO / "bags" / "stereo_room"
DEFAULT_STEREO_METHODS = ("A48",)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
POINTCLOUD2 = m.TYPES["sensor_msgs/msg/PointCloud2"]
POINT_FIELD = m.TYPES["sensor_msgs/msg/PointField"]


@dataclass
class Frames:
    """Frames of one source: RGB images, header stamps, CameraInfo, optional ground truth."""

    name: str
    images: list[np.ndarray]
    headers: list
    camera_info: object
    truth: list[np.ndarray] | None = None  # world-from-camera 4x4 per frame


@dataclass
class Row:
    source: str
    method: str
    pairs: int
    failures: int
    failure_reasons: dict[str, int]
    inliers: float  # mean over successful steps
    inlier_ratio: float
    rotation_median: float = math.nan
    rotation_p90: float = math.nan
    direction_median: float = math.nan
    direction_p90: float = math.nan
    metric: bool = False  # the steps have their own length (stereo), scored below
    # Step length error in % of the true length (metric rows): |.| median, p90, and the
    # signed median.
    scale_median: float = math.nan
    scale_p90: float = math.nan
    scale_bias: float = math.nan
    # Median normalised squared errors per degree of freedom (normalised_errors).
    translation_nees: float = math.nan
    rotation_nees: float = math.nan
    trials: int = 1  # VO runs pooled (evaluate: the same matches in other orders)
    trajectory: list[list[float]] = field(default_factory=list, repr=False)  # world x, y, z


def _stats(values: list[float]) -> tuple[float, float]:
    if not values:
        return math.nan, math.nan
    return float(np.median(values)), float(np.percentile(values, 90))


# ----------------------------------------------------------------------------- sources

def read_bag(path: Path, image_topic: str | None = None) -> Frames:
    """Images (the first Image topic, or ``image_topic``), CameraInfo and PoseStamped ground
    truth (if the bag has a PoseStamped topic) of a rosbag2 bag."""
    with BagReader(path) as reader:
        topics = reader.topics()
        image_topic = image_topic or next(
            (t for t in reader.image_topics() if topics[t].msgtype == "sensor_msgs/msg/Image"),
            None)
        if image_topic is None:
            raise BagError(f"{path}: no sensor_msgs/Image topic to evaluate on")
        info_topic = next((t for t, s in topics.items()
                           if s.msgtype == "sensor_msgs/msg/CameraInfo"), None)
        pose_topic = next((t for t, s in topics.items()
                           if s.msgtype == "geometry_msgs/msg/PoseStamped"), None)
        if info_topic is None:
            raise BagError(f"{path}: no sensor_msgs/CameraInfo topic (the VO needs intrinsics)")
        images, headers, info, poses = [], [], None, {}
        wanted = [t for t in (image_topic, info_topic, pose_topic) if t]
        for conn, _, raw in reader.messages(reader.connections_for(wanted)):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == image_topic:
                rgb = to_extractor_input(image_to_numpy(msg), msg.encoding)
                images.append(cv2.cvtColor(rgb, cv2.COLOR_GRAY2RGB) if rgb.ndim == 2 else rgb)
                headers.append(msg.header)
            elif conn.topic == info_topic:
                info = info or msg
            else:
                q, p = msg.pose.orientation, msg.pose.position
                poses[m.header_ns(msg.header)] = make_pose(
                    quaternion_to_rotation([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z])
    truth = None
    if pose_topic:
        truth = [poses.get(m.header_ns(h)) for h in headers]
        if any(t is None for t in truth):
            raise BagError(f"{path}: {pose_topic} has no pose at some image stamps")
    return Frames(Path(path).name, images, headers, info, truth)


def read_sequence(folder: Path) -> Frames:
    """A folder of images (file-name order) with intrinsics.yaml; stamps from rate_hz."""
    intrinsics = m.load_intrinsics(folder / "intrinsics.yaml")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(files) < 2:
        raise BagError(f"{folder}: fewer than two images")
    period_ns = round(1e9 / (intrinsics.rate_hz or 10.0))
    images, headers = [], []
    for index, path in enumerate(files):
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BagError(f"{path}: OpenCV cannot read this image")
        images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        headers.append(m.header(index * period_ns, "camera"))
    return Frames(folder.name, images, headers, m.camera_info(intrinsics, headers[0]))


@dataclass
class StereoFrames:
    """A rectified stereo pair's frames: Image messages of both cameras (one per instant, in
    order), their CameraInfos, and the left camera's world-from-camera ground truth."""

    name: str
    left: list
    right: list
    left_info: object
    right_info: object
    truth: list[np.ndarray]


def read_stereo_bag(path: Path, left: str = "cam0", right: str = "cam1") -> StereoFrames:
    """``/<left>/image``, ``/<right>/image``, both ``camera_info`` and ``/<left>/pose`` of a
    rig bag (bags/README.md, "Camera rigs")."""
    wanted = {f"/{camera}/{what}" for camera in (left, right) for what in ("image",
                                                                          "camera_info")}
    wanted.add(f"/{left}/pose")
    with BagReader(path) as reader:
        missing = sorted(wanted - set(reader.topics()))
        if missing:
            raise BagError(f"{path}: no {', '.join(missing)} (a stereo bag has /<camera>/image, "
                           "/<camera>/camera_info and the left camera's /<camera>/pose)")
        images: dict[str, list] = {left: [], right: []}
        infos: dict[str, object] = {}
        poses = {}
        for conn, _, raw in reader.messages(reader.connections_for(sorted(wanted))):
            msg = reader.deserialize(raw, conn.msgtype)
            camera, what = conn.topic.strip("/").split("/")
            if what == "image":
                images[camera].append(msg)
            elif what == "camera_info":
                infos.setdefault(camera, msg)
            else:
                q, p = msg.pose.orientation, msg.pose.position
                poses[m.header_ns(msg.header)] = make_pose(
                    quaternion_to_rotation([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z])
    if len(images[left]) != len(images[right]):
        raise BagError(f"{path}: {len(images[left])} {left} images but {len(images[right])} "
                       f"{right} images; a stereo pair has one of each per instant")
    truth = [poses.get(m.header_ns(msg.header)) for msg in images[left]]
    if any(pose is None for pose in truth):
        raise BagError(f"{path}: /{left}/pose has no pose at some {left} image stamps")
    return StereoFrames(Path(path).name, images[left], images[right], infos[left],
                        infos[right], truth)


# ----------------------------------------------------------------------------- evaluation

def evaluate(method, frames: Frames, settings: VOSettings, trials: int = 1,
             on_frame: Callable[[], object] | None = None) -> Row:
    """Detect, match and run the VO over ``frames``; errors against its ground truth;
    ``on_frame`` is called after each frame's detection (a progress bar).

    ``trials`` > 1 runs the VO that many times over the same matches, fed in another seeded
    order each time (the first in match order), so USAC draws other minimal samples; the row
    pools the steps of all runs. On short steps one draw decides a direction error by several
    degrees (docs/vo.md), which a pooled median does not depend on.
    """
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    features = []
    for image in frames.images:
        features.append(method.detect(image))
        if on_frame is not None:
            on_frame()
    matches = [method.match(features[k][1], features[k + 1][1])
               for k in range(len(features) - 1)]
    truth = frames.truth
    scale = None
    if truth is not None:
        scale = GroundTruthScale(len(truth))
        for header, pose in zip(frames.headers, truth):
            scale.add((header.stamp.sec, header.stamp.nanosec), pose[:3, 3])
    records = []
    for trial in range(trials):
        orders = np.random.default_rng(trial)
        messages = []
        for k, (idx0, idx1) in enumerate(matches):
            if trial:
                order = orders.permutation(len(idx0))
                idx0, idx1 = idx0[order], idx1[order]
            messages.append(matches_to_pointcloud2(
                features[k][0][idx0], features[k + 1][0][idx1], np.ones(len(idx0), np.float32),
                idx0, idx1, frames.headers[k], frames.headers[k + 1], POINTCLOUD2, POINT_FIELD))
        records += odometry_records(((msg, frames.camera_info) for msg in messages),
                                    settings, ground_truth=scale)
    return score(frames.name, method.name, records, truth, trials=trials)


def score(source: str, method: str, records: Sequence[OdometryRecord],
          truth: Sequence[np.ndarray] | None, metric: bool = False, trials: int = 1) -> Row:
    """A row of one method's records (one per consecutive frame pair) against the
    world-from-camera ``truth`` per frame (None: inliers and failures only). ``metric``: the
    steps have their own length (stereo), so their length error is scored too. ``records``
    may hold ``trials`` runs over the same pairs, one after the other: the statistics pool
    them, failures count over all of them and the trajectory is the first run's."""
    pairs = len(records) // trials
    ok = [r for r in records if r.step.ok]
    failures: dict[str, int] = {}
    for record in records:
        if not record.step.ok:
            failures[record.step.reason] = failures.get(record.step.reason, 0) + 1
    row = Row(source, method, pairs, len(records) - len(ok), failures,
              float(np.mean([r.step.inliers for r in ok])) if ok else 0.0,
              float(np.mean([r.step.inlier_ratio for r in ok])) if ok else 0.0, metric=metric,
              trials=trials)
    if truth is None:
        return row
    rotation_errors, direction_errors, length_errors, normalised = [], [], [], []
    for index, record in enumerate(records):
        k = index % pairs
        if record.step.ok:
            relative = np.linalg.inv(truth[k]) @ truth[k + 1]
            motion = record.step.motion
            rotation_errors.append(rotation_error_deg(motion[:3, :3], relative[:3, :3]))
            direction_errors.append(direction_error_deg(motion[:3, 3], relative[:3, 3]))
            length_errors.append(step_length_error_percent(motion, relative))
            normalised.append(normalised_errors(motion, relative, record.step.covariance))
    row.rotation_median, row.rotation_p90 = _stats(rotation_errors)
    row.direction_median, row.direction_p90 = _stats(direction_errors)
    if metric and length_errors:
        row.scale_median, row.scale_p90 = _stats(np.abs(length_errors).tolist())
        row.scale_bias = float(np.median(length_errors))
    if normalised:
        row.translation_nees, row.rotation_nees = np.median(normalised, axis=0).tolist()
    optical_from_odom = make_pose(BODY_FROM_OPTICAL.T, np.zeros(3))
    row.trajectory = [truth[0][:3, 3].tolist()] + [
        (truth[0] @ optical_from_odom @ r.pose)[:3, 3].tolist() for r in records[:pairs]]
    return row


def evaluate_stereo(variant: str, frames: StereoFrames, settings: VOSettings,
                    weights: str | None = None, max_keypoints: int = 1024,
                    on_frame: Callable[[], object] | None = None) -> tuple[Row, Row]:
    """(stereo row, monocular row) of one CLIDD variant over a stereo bag, through the nodes'
    objects: the rig extractor's batched pass per instant (FeaturePipeline.process_set,
    sub-pixel keypoints), the matcher's dual-softmax for the left camera's sequential pairs
    and for left:right, then the stereo VO, and beside it the monocular VO on the same
    sequential matches (step lengths from the ground truth, as ``evaluate``). ``on_frame``
    is called after each instant (a progress bar)."""
    from ..pipeline import (  # torch: imported only when a network runs
        ExtractorSettings,
        FeaturePipeline,
        FrameMatcher,
        Incompatible,
        MalformedInput,
        MatchSettings,
        decode_features,
    )

    def matched(frame0, frame1):
        result = matcher.match(frame0, frame1)
        if isinstance(result, Incompatible):  # one extractor made both: a defect, not input
            raise RuntimeError(result.reason)
        return result.message

    pipeline = FeaturePipeline(ExtractorSettings(variant=variant, weights=weights or "",
                                                 max_keypoints=max_keypoints, subpixel=True),
                               features_cls=POINTCLOUD2)
    matcher = FrameMatcher(MatchSettings(), matches_cls=POINTCLOUD2)
    stereo = StereoMatchesOdometry(settings)
    stereo.set_camera_info(frames.left_info)
    stereo.set_right_camera_info(frames.right_info)
    lengths = GroundTruthScale(len(frames.truth))
    for msg, pose in zip(frames.left, frames.truth, strict=True):
        lengths.add((msg.header.stamp.sec, msg.header.stamp.nanosec), pose[:3, 3])
    # The monocular VO on the rectified images: P, like the stereo VO.
    mono = MatchesOdometry(settings, rectified=True, ground_truth=lengths)
    mono.set_camera_info(frames.left_info)
    stereo_records, mono_records, previous = [], [], None
    for k, pair in enumerate(zip(frames.left, frames.right, strict=True)):
        outcomes = pipeline.process_set(list(pair)).outcomes
        bad = [str(outcome) for outcome in outcomes if isinstance(outcome, MalformedInput)]
        if bad:
            raise BagError(f"{frames.name}: frame {k} cannot be extracted: {'; '.join(bad)}")
        left, right = (decode_features(outcome.message) for outcome in outcomes)
        if previous is not None:  # frame k-1's stereo matches are in: the step k-1 -> k
            sequential = matched(previous, left)
            stereo_records.append(stereo.process(sequential))
            mono_records.append(mono.process(sequential))
        stereo.add_stereo(matched(left, right))
        previous = left
        if on_frame is not None:
            on_frame()
    name = f"CLIDD-{variant}"
    return (score(frames.name, f"{name} stereo", stereo_records, frames.truth, metric=True),
            score(frames.name, f"{name} mono", mono_records, frames.truth))


def normalised_errors(motion: np.ndarray, truth: np.ndarray, covariance: np.ndarray
                      ) -> tuple[float, float]:
    """(translation, rotation) error of a step squared in its covariance's metric, per degree
    of freedom: about 0.8 at the median when the covariance is exact, less when conservative."""
    translation = motion[:3, 3] - truth[:3, 3]
    rotation = rotation_vector(motion[:3, :3] @ truth[:3, :3].T)
    return (float(translation @ np.linalg.solve(covariance[:3, :3], translation)) / 3,
            float(rotation @ np.linalg.solve(covariance[3:, 3:], rotation)) / 3)


def plot_trajectories(frames, rows: Sequence[Row], path: Path,
                      title: str = "monocular VO, step lengths from ground truth") -> None:
    """Top view (world x, y) of the ground truth (``frames.truth``) and each method's
    trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6.5, 5))
    truth = np.array([pose[:3, 3] for pose in frames.truth])
    axes.plot(truth[:, 0], truth[:, 1], "k-", linewidth=2.5, label="ground truth")
    for row in rows:
        xyz = np.array(row.trajectory)
        axes.plot(xyz[:, 0], xyz[:, 1], ".-", linewidth=1, markersize=3,
                  label=f"{row.method} (rot {row.rotation_median:.2f}°, "
                        f"dir {row.direction_median:.1f}°)")
    axes.set(xlabel="world x (m)", ylabel="world y (m)", aspect="equal",
             title=f"{frames.name}: {title}")
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


# ----------------------------------------------------------------------------- methods

def shipped_weights_available(variant: str) -> bool:
    return variant in load_manifest().get("variants", {}) and shipped_path(variant).is_file()


def build_methods(names: Sequence[str], weights: str | None, max_keypoints: int
                  ) -> tuple[list, list[str]]:
    """(methods, notes on rows skipped): CLIDD rows without shipped weights are skipped
    unless ``weights`` (a path or 'random') is given."""
    from .methods import clidd_method, opencv_method

    methods, skipped = [], []
    for name in names:
        if name.upper() in ("ORB", "SIFT"):
            methods.append(opencv_method(name.upper(), max_keypoints))
        elif name in VARIANTS:
            if weights is None and not shipped_weights_available(name):
                skipped.append(f"CLIDD-{name}: no shipped weights in clidd_ros/weights "
                               "(manifest.json); row skipped (pass --weights to use others)")
                continue
            # Sub-pixel keypoints: with parallax of a few pixels per step, translation
            # direction needs them (docs/vo.md).
            methods.append(clidd_method(name, weights, max_keypoints, subpixel=True))
        else:
            raise ValueError(f"unknown method {name!r}: a CLIDD variant "
                             f"({', '.join(VARIANTS)}), ORB or SIFT")
    return methods, skipped


# ----------------------------------------------------------------------------- report

def _fmt(value: float, digits: int) -> str:
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def format_table(rows: Sequence[Row]) -> list[str]:
    """Errors in degrees; with metric rows also the step-length error (%, |.| median, p90)."""
    scaled = any(r.metric for r in rows)
    lines = [f"{'source':<16}{'method':<28}{'pairs':>6}{'fail':>5}{'inl':>7}{'ratio':>7}"
             f"{'rot med':>9}{'rot p90':>9}{'dir med':>9}{'dir p90':>9}"
             + (f"{'len% med':>10}{'len% p90':>10}" if scaled else "")]
    for r in rows:
        lines.append(f"{r.source:<16}{r.method:<28}{r.pairs:>6}{r.failures:>5}"
                     f"{r.inliers:>7.0f}{r.inlier_ratio:>7.2f}"
                     f"{_fmt(r.rotation_median, 3):>9}{_fmt(r.rotation_p90, 3):>9}"
                     f"{_fmt(r.direction_median, 2):>9}{_fmt(r.direction_p90, 2):>9}"
                     + (f"{_fmt(r.scale_median, 2):>10}{_fmt(r.scale_p90, 2):>10}"
                        if scaled else ""))
    return lines


def _names(args) -> list[str]:
    listed = args.methods or ",".join(DEFAULT_STEREO_METHODS if args.stereo
                                      else DEFAULT_METHODS)
    return [name.strip() for name in listed.split(",") if name.strip()]


def run(args) -> tuple[list[Row], list[str]]:
    """Evaluate every method on every source; returns (rows, notes)."""
    settings = VOSettings(threshold_px=args.threshold_px)
    reason = settings.problem()
    if reason:
        raise ValueError(reason)
    if args.ransac_trials < 1:
        raise ValueError(f"--ransac-trials must be >= 1, got {args.ransac_trials}")
    if args.stereo:
        return run_stereo(args, settings)
    methods, notes = build_methods(_names(args), args.weights, args.max_keypoints)
    sources = [read_bag(bag, args.image_topic) for bag in (args.bag or [DEFAULT_BAG])]
    if not args.no_sequences:
        if args.sequences.is_dir():
            sources += [read_sequence(folder) for folder in sorted(args.sequences.iterdir())
                        if (folder / "intrinsics.yaml").is_file()]
        else:
            notes.append(f"{args.sequences}: absent; KITTI/TUM sequences skipped")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.max_frames:
        for source in sources:
            source.images, source.headers = (source.images[:args.max_frames],
                                             source.headers[:args.max_frames])
            source.truth = source.truth and source.truth[:args.max_frames]
    rows = _rows_of_sources(
        args, sources, sum(len(source.images) for source in sources) * len(methods),
        lambda source, on_frame: [evaluate(method, source, settings, args.ransac_trials,
                                           on_frame) for method in methods],
        "trajectory", notes)
    return rows, notes


def _rows_of_sources(args, sources: Sequence, frames: int,
                     rows_of: Callable[[object, Callable[[], object]], list[Row]],
                     plot_name: str, notes: list[str], **plot_options) -> list[Row]:
    """``rows_of(source, on_frame)`` for each source under one progress bar on stderr (as
    `clidd-bag process` has; ``frames``: its total, frames x methods), each source's
    trajectory plot where it has ground truth, and results.json."""
    rows = []
    with tqdm(total=frames, unit="frame", desc="vo", file=sys.stderr,
              disable=args.no_progress) as bar:
        for source in sources:
            bar.set_postfix_str(source.name, refresh=False)
            source_rows = rows_of(source, bar.update)
            rows += source_rows
            if source.truth is not None and source_rows:
                plot = args.out / f"{source.name}_{plot_name}.png"
                plot_trajectories(source, source_rows, plot, **plot_options)
                notes.append(f"trajectory plot: {plot}")
    _write_results(args.out, rows)
    return rows


def run_stereo(args, settings: VOSettings) -> tuple[list[Row], list[str]]:
    """--stereo: each CLIDD variant over each stereo bag (evaluate_stereo)."""
    variants, notes = [], []
    for name in _names(args):
        if name not in VARIANTS:
            raise ValueError(f"--stereo evaluates the nodes' CLIDD pipeline: {name!r} is not "
                             f"a CLIDD variant ({', '.join(VARIANTS)})")
        if args.weights is None and not shipped_weights_available(name):
            notes.append(f"CLIDD-{name}: no shipped weights in clidd_ros/weights "
                         "(manifest.json); row skipped (pass --weights to use others)")
            continue
        variants.append(name)
    sources = [read_stereo_bag(bag, args.left, args.right)
               for bag in (args.bag or [DEFAULT_STEREO_BAG])]
    args.out.mkdir(parents=True, exist_ok=True)
    if args.max_frames:
        for source in sources:
            source.left, source.right, source.truth = (
                source.left[:args.max_frames], source.right[:args.max_frames],
                source.truth[:args.max_frames])
    rows = _rows_of_sources(
        args, sources, sum(len(source.left) for source in sources) * len(variants),
        lambda source, on_frame: [row for variant in variants for row in evaluate_stereo(
            variant, source, settings, args.weights, args.max_keypoints, on_frame)],
        "stereo_trajectory", notes, title="stereo VO (metric), mono VO (true lengths)")
    return rows, notes


def _write_results(out: Path, rows: Sequence[Row]) -> None:
    (out / "results.json").write_text(json.dumps(
        [{k: v for k, v in asdict(r).items() if k != "trajectory"} for r in rows], indent=2))
