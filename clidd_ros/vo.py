"""ROS-free monocular visual-odometry front end on matched keypoints (numpy + OpenCV).

Per frame pair: pixels -> normalised image coordinates with the intrinsics and distortion
(``cv2.undistortPoints``, or ``cv2.fisheye`` for the equidistant model), the essential matrix
by ``cv2.findEssentialMat`` with ``USAC_MAGSAC``, the relative pose by ``cv2.recoverPose``
(cheirality check), then chained into a trajectory. Monocular translation has no scale: each
step is unit-norm by default, or ``scale`` long (a constant, or ground truth for evaluation).

Conventions. Frame 0 is the previous image, frame 1 the current one (as in the matches
layout, docs/message_layout.md). A *motion* is the 4x4 pose of camera 1 in camera 0's optical
frame (x right, y down, z forward): ``X0 = R @ X1 + t``. The trajectory is the pose of each
camera in the first camera's optical frame; :func:`odom_from_camera` re-expresses it in an
``odom`` frame at the first camera with REP-103 axes (x forward, y left, z up), which is what
the published Odometry uses (REP-105: odom -> camera frame).

A step fails (the pose stays where it was, the failure is counted by reason) when there are
too few matches, no essential matrix, or too few inliers; a matches message that does not
decode or holds non-finite coordinates, or no usable camera calibration, is a failure too.
Nothing here raises on bad input.

Covariance (docs/vo.md, "Covariance"): each step's comes from the Sampson fit on its inliers
(first order, keypoint noise taken as the inlier threshold), with the translation's direction
known to no better than ``MIN_DIRECTION_STD`` and its length only to ``SCALE_STD`` of itself
(monocular scale is not observed); it is propagated to first order along the chained pose.
Rows and columns are (x, y, z, rotation about x, y, z), the rotation a small angle about fixed
axes, as in nav_msgs/Odometry.

The same :class:`MatchesOdometry` drives the ``vo`` node and ``clidd-bag process --vo``
(:func:`odometry_records`), and :mod:`clidd_ros.stereo_vo` builds the metric stereo path on
it; :func:`odometry_message`, :func:`pose_stamped_message` and :func:`transform_message` build
the output messages of either flavour (rclpy or rosbags classes, given by the caller).
"""
from __future__ import annotations

import math
from collections import Counter, OrderedDict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from msg_adapters import AdapterError, MatchesMessage, check_finite, pointcloud2_to_matches
from msg_adapters.message_classes import nested_class

from .render.geometry import rotation_to_quaternion

# Rotation taking optical-frame vectors (x right, y down, z forward) to REP-103 body axes
# (x forward, y left, z up).
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# Failure reasons, as counted in VisualOdometry.failures and shown in diagnostics.
TOO_FEW_MATCHES, NO_MODEL, TOO_FEW_INLIERS = "too_few_matches", "no_model", "too_few_inliers"
MALFORMED, NO_CAMERA_INFO, BAD_CAMERA_INFO = "malformed", "no_camera_info", "bad_camera_info"
FAILURE_REASONS = (TOO_FEW_MATCHES, NO_MODEL, TOO_FEW_INLIERS, MALFORMED, NO_CAMERA_INFO,
                   BAD_CAMERA_INFO)

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
_FAR_POINT_BASELINES = 1e6
_REFINE_ROUNDS, _LM_ITERATIONS = 5, 10
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)

# Covariance (docs/vo.md, "Covariance", measured on bags/textured_room). Standard deviation
# of a step's length along its own direction, as a fraction of the length: monocular VO does
# not observe scale, and `scale` (a constant) is only a guess of it.
SCALE_STD = 1.0
# ... and of its direction (radians) at least: with a few pixels of parallax the direction
# error comes from keypoint bias more than from noise (CLIDD-A48: 4.4 deg median there).
MIN_DIRECTION_STD = math.radians(5.0)
# Variance (m^2, or (m/s)^2) of what a step says nothing about: the position with scale 0,
# the velocity of a step without a time difference.
UNOBSERVED_VARIANCE = 1e6


class CameraError(ValueError):
    """A camera calibration that the front end cannot use."""


# ----------------------------------------------------------------------------- geometry

def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return pose


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle of a rotation matrix, in degrees (robust near 0 and 180)."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return math.degrees(math.acos(cos))


def rotation_error_deg(estimated: np.ndarray, truth: np.ndarray) -> float:
    return rotation_angle_deg(np.asarray(estimated).T @ np.asarray(truth))


def direction_error_deg(estimated: np.ndarray, truth: np.ndarray) -> float:
    """Angle between two translation directions (signed: opposite directions give 180)."""
    a, b = np.asarray(estimated, float), np.asarray(truth, float)
    norms = np.linalg.norm(a) * np.linalg.norm(b)
    if norms == 0:
        return float("nan")
    return math.degrees(math.acos(np.clip(a @ b / norms, -1.0, 1.0)))


def odom_from_camera(pose: np.ndarray) -> np.ndarray:
    """A pose in the first camera's optical frame, expressed in the REP-103 odom frame."""
    return make_pose(BODY_FROM_OPTICAL, np.zeros(3)) @ pose


def rotated_covariance(rotation: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """A 6x6 (position, rotation) covariance re-expressed in axes rotated by ``rotation``."""
    block = np.kron(np.eye(2), rotation)
    return block @ covariance @ block.T


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """Axis times angle of a rotation matrix; cv2.Rodrigues gives zero below ~1e-5 rad, which
    would zero the numerical derivatives of a small rotation."""
    half = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0],
                     rotation[1, 0] - rotation[0, 1]]) / 2  # sin(angle) * axis
    if np.linalg.norm(half) < 1e-3 and np.trace(rotation) > 0:
        return half  # the angle differs from its sine by < 1e-9 rad here
    return cv2.Rodrigues(rotation)[0].ravel()


def skew(vector) -> np.ndarray:
    x, y, z = vector
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# ----------------------------------------------------------------------------- camera

@dataclass(frozen=True)
class CameraModel:
    """Intrinsics K (3x3), distortion coefficients and their model."""

    K: np.ndarray  # noqa: N815 - the usual name of the intrinsics matrix
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))
    model: str = "plumb_bob"

    def __post_init__(self):
        k = np.asarray(self.K, dtype=np.float64)
        d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        if k.shape != (3, 3) or not np.isfinite(k).all():
            raise CameraError(f"K must be a finite 3x3 matrix, got {k.tolist()}")
        if not (k[0, 0] > 0 and k[1, 1] > 0 and k[2, 2] == 1.0 and not k[2, :2].any()):
            raise CameraError(f"K = {k.ravel().tolist()} is not a calibration (fx, fy > 0, "
                              "last row 0 0 1); is the camera calibrated?")
        if not np.isfinite(d).all():
            raise CameraError(f"distortion has non-finite values: {d.tolist()}")
        if d.any() and self.model not in DISTORTION_MODELS:
            raise CameraError(f"distortion model {self.model!r} is not supported; use one of "
                              f"{', '.join(DISTORTION_MODELS)}")
        if d.any() and self.model == "equidistant" and d.size != 4:
            raise CameraError(f"the equidistant model needs 4 coefficients, got {d.size}")
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "distortion", d if d.any() else np.zeros(0))

    @classmethod
    def from_camera_info(cls, msg, rectified: bool = False) -> CameraModel:
        """From a sensor_msgs/CameraInfo of either flavour: K and D of the raw image, or with
        ``rectified`` the projection P's left 3x3 and no distortion (for image_rect)."""
        try:
            if rectified:
                p = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)
                return cls(p[:, :3])
            return cls(np.asarray(msg.k, dtype=np.float64).reshape(3, 3),
                       np.asarray(msg.d, dtype=np.float64), str(msg.distortion_model))
        except (AttributeError, TypeError, ValueError) as exc:
            if isinstance(exc, CameraError):
                raise
            raise CameraError(f"not a usable sensor_msgs/CameraInfo ({exc})") from exc

    @property
    def focal(self) -> float:
        return float(self.K[0, 0] + self.K[1, 1]) / 2.0

    def normalise(self, pixels) -> np.ndarray:
        """(N, 2) pixels -> (N, 2) undistorted normalised image coordinates (float64)."""
        points = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if len(points) == 0:
            return np.zeros((0, 2))
        if self.distortion.size == 0:
            homogeneous = np.concatenate([points[:, 0], np.ones((len(points), 1))], axis=1)
            normalised = homogeneous @ np.linalg.inv(self.K).T
            return normalised[:, :2] / normalised[:, 2:]
        if self.model == "equidistant":
            return cv2.fisheye.undistortPoints(points, self.K, self.distortion).reshape(-1, 2)
        return cv2.undistortPoints(points, self.K, self.distortion,
                                   criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)


# ----------------------------------------------------------------------------- one step

@dataclass(frozen=True)
class VOSettings:
    """Front-end parameters (the vo node's parameters of the same names)."""

    min_matches: int = 20  # fewer matches: failure, no estimate attempted
    min_inliers: int = 15  # fewer inliers passing the cheirality check: failure
    threshold_px: float = 1.0  # MAGSAC threshold, pixels (divided by the focal length)
    confidence: float = 0.999
    max_iterations: int = 1000
    scale: float = 1.0  # length of each step's translation (monocular: unknown; 1 = unit)
    # Stereo mode only (clidd_ros.stereo_vo): fewer usable stereo points at frame 0: failure;
    # stereo matches whose rows differ more are outliers (a rectified pair has none); points
    # with less disparity are too far for a metric depth.
    min_stereo_points: int = 15
    max_row_difference_px: float = 1.5
    min_disparity_px: float = 1.0

    def problem(self) -> str | None:
        if self.min_matches < 5:
            return f"min_matches must be >= 5 (the five-point minimum), got {self.min_matches}"
        if self.min_inliers < 5:
            return f"min_inliers must be >= 5, got {self.min_inliers}"
        if not self.threshold_px > 0:
            return f"threshold_px must be > 0, got {self.threshold_px}"
        if not 0.0 < self.confidence < 1.0:
            return f"confidence must be in (0, 1), got {self.confidence}"
        if self.max_iterations < 1:
            return f"max_iterations must be >= 1, got {self.max_iterations}"
        if not (self.scale >= 0 and math.isfinite(self.scale)):
            return f"scale must be finite and >= 0, got {self.scale}"
        if self.min_stereo_points < 4:
            return f"min_stereo_points must be >= 4 (PnP's minimum), got {self.min_stereo_points}"
        if not self.max_row_difference_px > 0:
            return f"max_row_difference_px must be > 0, got {self.max_row_difference_px}"
        if not self.min_disparity_px > 0:
            return f"min_disparity_px must be > 0, got {self.min_disparity_px}"
        return None

    def updated(self, values: Mapping[str, Any]) -> VOSettings:
        """These settings with the entries of ``values`` that name a setting replaced."""
        names = self.__dataclass_fields__
        return replace(self, **{key: value for key, value in values.items() if key in names})


@dataclass(frozen=True)
class StepResult:
    """One frame pair: the motion (pose of camera 1 in camera 0) or why there is none."""

    matches: int
    inliers: int = 0
    motion: np.ndarray | None = None  # 4x4; translation scaled (unit-norm by default)
    reason: str = ""  # a FAILURE_REASONS entry when the step failed
    # 6x6 of the motion in camera 0: (translation, rotation as exp(phi) R); None on failure
    covariance: np.ndarray | None = None
    detail: str = ""  # what was wrong (a malformed message, a calibration, the stereo pair)
    stereo_points: int = 0  # stereo mode: matches with a triangulated point at frame 0

    @property
    def ok(self) -> bool:
        return self.motion is not None

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0


def estimate_motion(points0: np.ndarray, points1: np.ndarray, settings: VOSettings,
                    focal: float, scale: float | None = None) -> StepResult:
    """Relative pose from (N, 2) *normalised* coordinates of matched points in frames 0 and 1.

    ``focal`` (pixels) converts ``settings.threshold_px`` to normalised units.
    """
    count = len(points0)
    if count < settings.min_matches:
        return StepResult(count, reason=TOO_FEW_MATCHES)
    p0 = np.ascontiguousarray(points0, dtype=np.float64)
    p1 = np.ascontiguousarray(points1, dtype=np.float64)
    if not (np.isfinite(p0).all() and np.isfinite(p1).all()):
        return StepResult(count, reason=NO_MODEL)
    essential, mask = cv2.findEssentialMat(
        p0, p1, np.eye(3), method=cv2.USAC_MAGSAC, prob=settings.confidence,
        threshold=settings.threshold_px / focal, maxIters=settings.max_iterations)
    if essential is None or essential.shape != (3, 3) or not np.isfinite(essential).all():
        return StepResult(count, reason=NO_MODEL)
    # The cheirality check drops points triangulated farther than distanceThresh baselines
    # (50 by default): with a small step most of a real scene is. Far points still vote.
    inliers, rotation, translation, mask, _ = cv2.recoverPose(
        essential, p0, p1, np.eye(3), distanceThresh=_FAR_POINT_BASELINES, mask=mask)
    if inliers < settings.min_inliers:
        return StepResult(count, int(inliers), reason=TOO_FEW_INLIERS)
    rotation, translation, selected = refine_motion(rotation, translation.ravel(), p0, p1,
                                                    mask.ravel() > 0,
                                                    settings.threshold_px / focal)
    inliers = int(selected.sum())
    if inliers < settings.min_inliers:  # the refined model's inliers
        return StepResult(count, inliers, reason=TOO_FEW_INLIERS)
    length = settings.scale if scale is None else scale
    covariance = motion_covariance(rotation, translation, length, p0[selected], p1[selected],
                                   settings.threshold_px / focal)
    return StepResult(count, inliers, _motion(rotation, translation, length), covariance=covariance)


def _motion(rotation: np.ndarray, translation: np.ndarray, length: float) -> np.ndarray:
    """recoverPose's convention is X1 = R X0 + t with |t| = 1; camera 1 in camera 0 is its
    inverse, with the translation ``length`` long."""
    return make_pose(rotation.T, -rotation.T @ translation * length)


def sampson_errors(rotation: np.ndarray, translation: np.ndarray, h0: np.ndarray,
                   h1: np.ndarray) -> np.ndarray:
    """First-order geometric (Sampson) distances of homogeneous normalised points (N, 3)
    to the epipolar geometry E = [t]x R of ``X1 = R X0 + t``."""
    tx, ty, tz = translation
    essential = np.array([[0.0, -tz, ty], [tz, 0.0, -tx], [-ty, tx, 0.0]]) @ rotation
    lines1, lines0 = h0 @ essential.T, h1 @ essential  # epipolar lines in image 1, image 0
    algebraic = np.einsum("ij,ij->i", h1, lines1)
    norm = lines1[:, 0] ** 2 + lines1[:, 1] ** 2 + lines0[:, 0] ** 2 + lines0[:, 1] ** 2
    return algebraic / np.sqrt(np.maximum(norm, 1e-300))


def _perturbed(rotation, translation, delta):
    """The 5-DoF neighbour of (R, unit t): R exp(delta[:3]), t moved in its tangent plane."""
    tangent = np.linalg.svd(translation[None])[2][1:]  # two unit vectors orthogonal to t
    moved = translation + delta[3:] @ tangent
    return rotation @ cv2.Rodrigues(delta[:3])[0], moved / np.linalg.norm(moved)


def _sampson_jacobian(rotation, translation, h0, h1, residuals, step=1e-7):
    """d(Sampson distances) / d(the 5 parameters of _perturbed), by forward differences."""
    return np.stack([(sampson_errors(*_perturbed(rotation, translation, step * axis), h0, h1)
                      - residuals) / step for axis in np.eye(5)], axis=1)


def _levenberg_marquardt(rotation, translation, h0, h1, iterations):
    """Least-squares Sampson refinement of (R, unit t) over the given correspondences."""
    residuals = sampson_errors(rotation, translation, h0, h1)
    cost, damping = residuals @ residuals, 1e-3
    for _ in range(iterations):
        jacobian = _sampson_jacobian(rotation, translation, h0, h1, residuals)
        normal, gradient = jacobian.T @ jacobian, jacobian.T @ residuals
        while damping < 1e8:
            delta = -np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12),
                                     gradient)
            candidate = _perturbed(rotation, translation, delta)
            candidate_residuals = sampson_errors(*candidate, h0, h1)
            if candidate_residuals @ candidate_residuals < cost:
                (rotation, translation), residuals = candidate, candidate_residuals
                cost, damping = residuals @ residuals, damping / 10
                break
            damping *= 10
        else:
            break  # no step lowers the cost: converged
    return rotation, translation


def refine_motion(rotation: np.ndarray, translation: np.ndarray, p0: np.ndarray,
                  p1: np.ndarray, inliers: np.ndarray, threshold: float,
                  rounds: int = _REFINE_ROUNDS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polish a RANSAC pose: least squares on the inliers, re-select inliers (Sampson
    distance < ``threshold``, normalised units), repeat until the set settles.

    OpenCV's essential-matrix estimate comes from minimal samples and is noticeably less
    accurate than a fit to all inliers, most of all with many outliers. Returns
    (R, unit t) in recoverPose's convention and the inlier mask.
    """
    h0 = np.column_stack([p0, np.ones(len(p0))])
    h1 = np.column_stack([p1, np.ones(len(p1))])
    translation = translation / np.linalg.norm(translation)
    for _ in range(rounds):
        rotation, translation = _levenberg_marquardt(rotation, translation, h0[inliers],
                                                     h1[inliers], _LM_ITERATIONS)
        selected = np.abs(sampson_errors(rotation, translation, h0, h1)) < threshold
        if (selected == inliers).all() or selected.sum() < 5:
            break
        inliers = selected
    return rotation, translation, inliers


def motion_covariance(rotation: np.ndarray, translation: np.ndarray, length: float,
                      p0: np.ndarray, p1: np.ndarray, noise: float,
                      min_direction_std: float = MIN_DIRECTION_STD) -> np.ndarray:
    """6x6 covariance of the motion :func:`_motion` builds from (R, unit t) fitted to the
    inliers ``p0``, ``p1`` (normalised): (translation, rotation phi of exp(phi) R_motion),
    both in camera 0.

    First order: noise^2 (J^T J)^-1 over the 5 fitted parameters, mapped through the motion.
    ``noise`` (normalised units) is the inlier threshold, not the residuals' spread: keypoint
    errors are neither independent nor Gaussian, and on bags/textured_room the spread
    (0.21 px for CLIDD-A48) made rotation errors 5x their predicted deviation, the threshold
    (1 px) 1x. Then the translation: at least ``min_direction_std`` across it, SCALE_STD of
    its length along it, which the fit does not see.
    """
    h0 = np.column_stack([p0, np.ones(len(p0))])
    h1 = np.column_stack([p1, np.ones(len(p1))])
    residuals = sampson_errors(rotation, translation, h0, h1)
    jacobian = _sampson_jacobian(rotation, translation, h0, h1, residuals)
    information = jacobian.T @ jacobian
    # A tiny ridge keeps a degenerate fit (no parallax) finite: its variances become huge.
    information += 1e-12 * max(np.trace(information), 1e-300) * np.eye(5)
    parameters = noise ** 2 * np.linalg.inv(information)

    nominal = _motion(rotation, translation, length)
    step = 1e-6
    columns = []
    for axis in np.eye(5):
        moved = _motion(*_perturbed(rotation, translation, step * axis), length)
        phi = rotation_vector(moved[:3, :3] @ nominal[:3, :3].T)
        columns.append(np.concatenate([moved[:3, 3] - nominal[:3, 3], phi]) / step)
    mapping = np.stack(columns, axis=1)
    covariance = mapping @ parameters @ mapping.T
    if length > 0:
        along = np.outer(nominal[:3, 3], nominal[:3, 3]) / length ** 2
        covariance[:3, :3] += length ** 2 * (SCALE_STD ** 2 * along
                                             + min_direction_std ** 2 * (np.eye(3) - along))
    else:  # scale 0: orientation only, the position is not estimated
        covariance[:3, :3] += UNOBSERVED_VARIANCE * np.eye(3)
    return (covariance + covariance.T) / 2


# ----------------------------------------------------------------------------- trajectory

class VisualOdometry:
    """Chains step motions into the pose of the current camera in the first camera's frame.

    A failed step keeps the pose and counts its reason in ``failures``.
    """

    def __init__(self, settings: VOSettings | None = None):
        settings = settings or VOSettings()
        reason = settings.problem()
        if reason:
            raise ValueError(reason)
        self.settings = settings
        self.pose = np.eye(4)
        # Of the pose, in the first camera's frame (position, rotation about fixed axes): the
        # first camera defines the frame, so it starts exact.
        self.covariance = np.zeros((6, 6))
        self.steps = 0
        self.failures: Counter[str] = Counter()

    def step(self, pixels0, pixels1, camera: CameraModel, scale: float | None = None
             ) -> StepResult:
        """One frame pair of matched (N, 2) pixel coordinates; chains the motion on success."""
        points0, points1 = camera.normalise(pixels0), camera.normalise(pixels1)
        return self.apply(estimate_motion(points0, points1, self.settings, camera.focal, scale))

    def apply(self, result: StepResult) -> StepResult:
        self.steps += 1
        if result.ok:
            # First order: the step's errors, turned into this frame, add to the pose's, and
            # the rotation error so far swings the step's translation.
            rotation = self.pose[:3, :3]
            carried = np.eye(6)
            carried[:3, 3:] = -skew(rotation @ result.motion[:3, 3])
            self.covariance = (carried @ self.covariance @ carried.T
                               + rotated_covariance(rotation, result.covariance))
            self.pose = self.pose @ result.motion
        else:
            self.failures[result.reason] += 1
        return result

    def fail(self, reason: str, matches: int = 0, detail: str = "") -> StepResult:
        """Count a step that could not be attempted (malformed input, no calibration)."""
        return self.apply(StepResult(matches, reason=reason, detail=detail))

    @property
    def failure_count(self) -> int:
        return sum(self.failures.values())


# ----------------------------------------------------------------------------- messages in

Stamp = tuple[int, int]


def stamp_ns(stamp: Stamp) -> int:
    return int(stamp[0]) * 1_000_000_000 + int(stamp[1])


@dataclass(frozen=True)
class OdometryRecord:
    """What one matches message produced: the pose (REP-103 odom frame) after this step."""

    stamp: Stamp | None  # frame 1's stamp; None when the message had no readable header
    stamp0: Stamp | None
    frame_id: str  # the camera frame (frame 1's header frame_id)
    pose: np.ndarray  # 4x4 camera in odom, after the step (unchanged on failure)
    covariance: np.ndarray  # 6x6 of ``pose`` in odom (position, rotation about odom's axes)
    step: StepResult
    gap: bool = False  # frame 0 is not the previous message's frame 1: a step is missing

    @property
    def dt(self) -> float:
        if self.stamp is None or self.stamp0 is None:
            return 0.0
        return (stamp_ns(self.stamp) - stamp_ns(self.stamp0)) * 1e-9

    @property
    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """(linear, angular) velocity of the step in the camera frame (zeros without one)."""
        if not self.step.ok or self.dt <= 0:
            return np.zeros(3), np.zeros(3)
        twist = _twist(self.step.motion[:3, :3], self.step.motion[:3, 3], self.dt)
        return twist[:3], twist[3:]

    @property
    def twist_covariance(self) -> np.ndarray:
        """6x6 of :attr:`velocity` in the camera frame: the step's covariance through the
        velocity's first-order Jacobian (unobserved without a step or a time difference)."""
        if not self.step.ok or self.dt <= 0:
            return UNOBSERVED_VARIANCE * np.eye(6)
        rotation, translation = self.step.motion[:3, :3], self.step.motion[:3, 3]
        nominal, step = _twist(rotation, translation, self.dt), 1e-6
        jacobian = np.stack([
            (_twist(cv2.Rodrigues(step * axis[3:])[0] @ rotation, translation + step * axis[:3],
                    self.dt) - nominal) / step for axis in np.eye(6)], axis=1)
        return jacobian @ self.step.covariance @ jacobian.T


def _twist(rotation: np.ndarray, translation: np.ndarray, dt: float) -> np.ndarray:
    """(linear, angular) velocity in camera 1 of the motion (rotation, translation) over dt."""
    angular = rotation_vector(rotation) / dt
    return np.concatenate([rotation.T @ translation / dt, angular])


class GroundTruthScale:
    """Step lengths from ground-truth positions keyed by stamp (evaluation only)."""

    def __init__(self, size: int = 1000):
        self._positions: OrderedDict[int, np.ndarray] = OrderedDict()
        self._size = size

    def add(self, stamp: Stamp, position) -> None:
        self._positions[stamp_ns(stamp)] = np.asarray(position, dtype=np.float64).reshape(3)
        while len(self._positions) > self._size:
            self._positions.popitem(last=False)

    def between(self, stamp0: Stamp, stamp1: Stamp) -> float | None:
        p0, p1 = self._positions.get(stamp_ns(stamp0)), self._positions.get(stamp_ns(stamp1))
        return None if p0 is None or p1 is None else float(np.linalg.norm(p1 - p0))


def calibration_key(msg) -> tuple:
    """What identifies a CameraInfo's calibration (K, D, model, P), to parse each one once."""
    try:
        return (tuple(np.asarray(msg.k, float).ravel()), tuple(np.asarray(msg.d, float)),
                str(msg.distortion_model), tuple(np.asarray(msg.p, float).ravel()))
    except (AttributeError, TypeError, ValueError) as exc:
        return ("unreadable", str(exc))


def decode_matches(msg) -> MatchesMessage:
    """A matches PointCloud2, unpacked; AdapterError naming the field when it does not decode
    or holds non-finite values."""
    matches = pointcloud2_to_matches(msg)
    check_finite(matches)
    return matches


def _header_stamp(msg) -> tuple[Stamp | None, str]:
    try:
        return (int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)), \
            str(msg.header.frame_id)
    except (AttributeError, TypeError, ValueError):
        return None, ""


class MatchesOdometry:
    """Matches PointCloud2 messages + CameraInfo -> :class:`OdometryRecord` per message.

    Never raises on a message: undecodable matches, a missing or unusable calibration and
    too few matches or inliers are counted failures that keep the pose.
    """

    def __init__(self, settings: VOSettings | None = None, rectified: bool = False,
                 ground_truth: GroundTruthScale | None = None):
        self.vo = VisualOdometry(settings)
        self.rectified = rectified
        self.ground_truth = ground_truth
        self.gaps = 0
        self._camera_key: tuple | None = None
        self._camera: CameraModel | None = None
        self._camera_error = ""
        self._last_stamp: Stamp | None = None

    @property
    def camera(self) -> CameraModel | None:
        """The calibration in use (None before a usable CameraInfo)."""
        return self._camera

    @property
    def camera_error(self) -> str:
        """Why the latest CameraInfo is unusable ('' when it is fine or none came yet)."""
        return self._camera_error

    def set_camera_info(self, msg) -> None:
        """Parse ``msg`` once per distinct calibration; keep the error text if unusable."""
        key = calibration_key(msg)
        if key == self._camera_key:
            return
        self._camera_key = key
        try:
            self._camera, self._camera_error = CameraModel.from_camera_info(msg, self.rectified), ""
        except CameraError as exc:
            self._camera, self._camera_error = None, str(exc)

    def process(self, matches_msg, camera_info=None) -> OdometryRecord:
        """One matches message; ``camera_info`` (if given) updates the calibration first."""
        if camera_info is not None:
            self.set_camera_info(camera_info)
        stamp, frame_id = _header_stamp(matches_msg)
        try:
            matches = decode_matches(matches_msg)
        except AdapterError as exc:
            return self._record(stamp, None, frame_id, self.vo.fail(MALFORMED, detail=str(exc)))
        gap = self._last_stamp is not None and matches.stamp0 != self._last_stamp
        self._last_stamp = matches.stamp1
        self.gaps += int(gap)
        return self._record(stamp, matches.stamp0, frame_id, self._step(matches), gap)

    def _step(self, matches: MatchesMessage) -> StepResult:
        """The motion of one decoded matches message, chained (or a counted failure)."""
        count = len(matches.keypoints0)
        if self._camera is None:
            return self.vo.fail(BAD_CAMERA_INFO if self._camera_error else NO_CAMERA_INFO,
                                count)
        scale = None
        if self.ground_truth is not None:
            scale = self.ground_truth.between(matches.stamp0, matches.stamp1)
        return self.vo.step(matches.keypoints0, matches.keypoints1, self._camera, scale)

    def _record(self, stamp, stamp0, frame_id, step, gap=False) -> OdometryRecord:
        return OdometryRecord(stamp, stamp0, frame_id, odom_from_camera(self.vo.pose),
                              rotated_covariance(BODY_FROM_OPTICAL, self.vo.covariance), step, gap)


def odometry_records(pairs: Iterable[tuple[Any, Any]], settings: VOSettings | None = None,
                     rectified: bool = False,
                     ground_truth: GroundTruthScale | None = None) -> Iterator[OdometryRecord]:
    """The offline twin of the vo node: (matches PointCloud2, CameraInfo or None) pairs in
    time order -> one record per matches message (None keeps the last calibration)."""
    tracker = MatchesOdometry(settings, rectified, ground_truth)
    for matches_msg, camera_info in pairs:
        yield tracker.process(matches_msg, camera_info)


# ----------------------------------------------------------------------------- messages out

def build_message(msg_cls: type, values: Mapping[str, Any]):
    """``msg_cls(**values)`` where nested mappings (and lists of them) become the field's own
    message class, of the same flavour (rclpy or rosbags) as ``msg_cls``."""
    fields = {}
    for name, value in values.items():
        if isinstance(value, Mapping):
            value = build_message(nested_class(msg_cls, name), value)
        elif isinstance(value, list) and value and isinstance(value[0], Mapping):
            element = nested_class(msg_cls, name)
            value = [build_message(element, item) for item in value]
        fields[name] = value
    return msg_cls(**fields)


def _header(stamp: Stamp, frame_id: str) -> dict:
    return {"stamp": {"sec": int(stamp[0]), "nanosec": int(stamp[1])}, "frame_id": frame_id}


def _xyz(vector) -> dict:
    return {"x": float(vector[0]), "y": float(vector[1]), "z": float(vector[2])}


def _pose(pose: np.ndarray) -> dict:
    q = rotation_to_quaternion(pose[:3, :3])
    return {"position": _xyz(pose[:3, 3]), "orientation": {**_xyz(q), "w": float(q[3])}}


def odometry_message(record: OdometryRecord, msg_cls: type, odom_frame: str,
                     child_frame: str):
    """nav_msgs/Odometry: pose of ``child_frame`` in ``odom_frame``, the step's velocity in
    ``child_frame``, each with its covariance (module docstring). ``record.stamp`` must be set.
    """
    linear, angular = record.velocity
    return build_message(msg_cls, {
        "header": _header(record.stamp, odom_frame), "child_frame_id": child_frame,
        "pose": {"pose": _pose(record.pose), "covariance": record.covariance.ravel()},
        "twist": {"twist": {"linear": _xyz(linear), "angular": _xyz(angular)},
                  "covariance": record.twist_covariance.ravel()},
    })


def pose_stamped_message(record: OdometryRecord, msg_cls: type, odom_frame: str):
    return build_message(msg_cls, {"header": _header(record.stamp, odom_frame),
                                   "pose": _pose(record.pose)})


def transform_message(record: OdometryRecord, msg_cls: type, odom_frame: str,
                      child_frame: str):
    """tf2_msgs/TFMessage holding the odom -> child transform."""
    pose = _pose(record.pose)
    return build_message(msg_cls, {"transforms": [{
        "header": _header(record.stamp, odom_frame), "child_frame_id": child_frame,
        "transform": {"translation": pose["position"], "rotation": pose["orientation"]}}]})
