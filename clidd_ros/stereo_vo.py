"""ROS-free stereo visual odometry: metric steps from a rectified stereo pair (numpy + OpenCV).

Per time step k: the left camera's sequential matches (frame k-1 -> k) and the left:right
stereo matches of frame k-1, as the matcher's rig mode publishes them (``<left>/matches``,
``<left>/<right>/matches``). The stereo matches are triangulated in the rectified pair (depth
= fx * baseline / disparity, the baseline from the right camera's ``P[0][3] = -fx *
baseline``), the sequential matches that start at a triangulated keypoint (the same row of
frame k-1's features message) give 3-D -> 2-D correspondences, and ``cv2.solvePnPRansac``
plus Levenberg-Marquardt on the inliers give the motion of the left camera, in metres.
docs/vo.md ("Stereo") says why PnP and not the essential matrix scaled by depths.

Conventions are :mod:`clidd_ros.vo`'s (a motion is the pose of camera 1 in camera 0, X0 = R
X1 + t; the odom frame has REP-103 axes at the first left camera), and so are the failures:
a step that cannot give a pose is counted by reason and keeps the pose. Stereo adds
``no_stereo_matches`` (none for frame k-1, or matches of other features), ``too_few_stereo_points``
and ``not_rectified`` (the stereo matches' rows disagree: the images are not rectified); an
unusable pair of calibrations (no baseline, different intrinsics, a vertical baseline,
swapped cameras) is ``bad_camera_info`` with the reason. Nothing here raises on bad input.

Covariance (docs/vo.md, "Stereo"): first order over the PnP fit, with each residual's noise
the keypoint noise of frame k plus the triangulated point's (keypoint noise at frame k-1 in
both images through the triangulation), both taken as the inlier threshold as in the
monocular path; at least ``MIN_STEP_STD`` of the step along and across it. Translation is
metric, so there is no unknown-scale term.
"""
from __future__ import annotations

import math
from collections import Counter, OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from msg_adapters import AdapterError, MatchesMessage

from .vo import (
    BAD_CAMERA_INFO,
    FAILURE_REASONS,
    NO_CAMERA_INFO,
    NO_MODEL,
    TOO_FEW_INLIERS,
    TOO_FEW_MATCHES,
    CameraError,
    CameraModel,
    MatchesOdometry,
    StepResult,
    VOSettings,
    calibration_key,
    decode_matches,
    make_pose,
    rotation_vector,
    stamp_ns,
)

NO_STEREO_MATCHES, TOO_FEW_STEREO_POINTS = "no_stereo_matches", "too_few_stereo_points"
NOT_RECTIFIED = "not_rectified"
STEREO_FAILURE_REASONS = (*FAILURE_REASONS, NO_STEREO_MATCHES, TOO_FEW_STEREO_POINTS,
                          NOT_RECTIFIED)
# What happened to each stereo matches message: stereo_received = used + unused + malformed
# + the ones still waiting (StereoMatchesOdometry.drain_stereo counts those as unused).
STEREO_COUNTS = ("stereo_received", "stereo_used", "stereo_unused", "stereo_malformed")
STEREO_KEPT = 30  # stereo matches messages kept for the sequential step that will need them

# Covariance floor (docs/vo.md, "Stereo"): standard deviation of a step's translation, along
# and across it, at least this fraction of its length. The first-order term sees independent
# keypoint noise only; a disparity bias (the same on every point: rectification or matching)
# scales a whole step, which no fit to that step can see. On bags/stereo_room the signed
# median length error was -0.4 %, the 90th percentile of its size 1.4 %.
MIN_STEP_STD = 0.01

_REFINE_ROUNDS = 5
_CALIBRATION_ATOL = 1e-9


# ----------------------------------------------------------------------------- the rig

def _projection(msg, side: str) -> np.ndarray:
    try:
        projection = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)
    except (AttributeError, TypeError, ValueError) as exc:
        raise CameraError(f"{side} camera_info: no usable projection matrix P ({exc})") from exc
    if not np.isfinite(projection).all():
        raise CameraError(f"{side} camera_info: P has non-finite values: "
                          f"{projection.ravel().tolist()}")
    return projection


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair: the intrinsics both images share (P's left 3x3) and the
    baseline in metres (the right camera's centre on the left camera's x axis)."""

    camera: CameraModel
    baseline: float

    @classmethod
    def from_camera_infos(cls, left, right) -> StereoCamera:
        """From the two sensor_msgs/CameraInfo of a rectified pair (ROS stereo convention:
        the same P 3x3, left Tx = 0, right ``P[0][3] = Tx = -fx * baseline``). CameraError
        naming what is wrong otherwise. The images matched must be the rectified ones: P
        applies, K, D and R are not used."""
        left_p, right_p = _projection(left, "left"), _projection(right, "right")
        try:
            camera = CameraModel(left_p[:, :3])
        except CameraError as exc:
            raise CameraError(f"left camera_info P: {exc}") from exc
        if not np.allclose(left_p[:, :3], right_p[:, :3], rtol=1e-6, atol=_CALIBRATION_ATOL):
            raise CameraError(
                f"left and right camera_info P differ in their 3x3 ({left_p[:, :3].ravel()} vs "
                f"{right_p[:, :3].ravel()}): not a rectified pair (both images must be "
                "rectified to one camera matrix)")
        if abs(left_p[0, 3]) > _CALIBRATION_ATOL:
            raise CameraError(f"left camera_info has P[0][3] = {left_p[0, 3]:g}, expected 0: "
                              "is it the right camera's? (left: Tx = 0, right: Tx = -fx * "
                              "baseline)")
        off_axis = np.abs(np.concatenate([left_p[1:, 3], right_p[1:, 3]]))
        if (off_axis > _CALIBRATION_ATOL).any():
            raise CameraError(
                f"P[1][3] and P[2][3] must be 0 (got left {left_p[1:, 3].tolist()}, right "
                f"{right_p[1:, 3].tolist()}): the baseline is not along x, only horizontally "
                "rectified pairs are supported")
        fx = camera.K[0, 0]
        baseline = -right_p[0, 3] / fx
        if abs(right_p[0, 3]) <= _CALIBRATION_ATOL:
            raise CameraError("right camera_info has P[0][3] = 0: no baseline (a stereo "
                              "calibration sets Tx = -fx * baseline; is it the left camera's "
                              "camera_info?)")
        if baseline < 0:
            raise CameraError(f"right camera_info has P[0][3] = {right_p[0, 3]:g} > 0: a "
                              f"negative baseline ({baseline:g} m), the right camera would be "
                              "left of the left one: are left and right swapped?")
        return cls(camera, float(baseline))

    def triangulate(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) points in the left camera (metres) of rectified (N, 2) pixel matches with
        positive disparity, and the (N, 3, 3) Jacobians d point / d (x_left, y_left, x_right).
        The row comes from the left image."""
        fx, fy, cx, cy = self.camera.K[0, 0], self.camera.K[1, 1], self.camera.K[0, 2], \
            self.camera.K[1, 2]
        disparity = left[:, 0] - right[:, 0]
        ratio = self.baseline / disparity  # = depth / fx
        u, v = left[:, 0] - cx, (left[:, 1] - cy) * fx / fy
        points = np.column_stack([u * ratio, v * ratio, fx * ratio])
        by_disparity = ratio / disparity  # d ratio / d x_right = -d ratio / d x_left
        jacobians = np.zeros((len(left), 3, 3))
        jacobians[:, 0, 0], jacobians[:, 0, 2] = ratio - u * by_disparity, u * by_disparity
        jacobians[:, 1, 0], jacobians[:, 1, 2] = -v * by_disparity, v * by_disparity
        jacobians[:, 1, 1] = ratio * fx / fy
        jacobians[:, 2, 0], jacobians[:, 2, 2] = -fx * by_disparity, fx * by_disparity
        return points, jacobians


@dataclass(frozen=True)
class StereoPoints:
    """The usable stereo matches of one instant, triangulated (or why there are none)."""

    matches: int  # stereo matches in the message
    indices: np.ndarray  # (N,) rows of the left features message
    pixels: np.ndarray  # (N, 2) left keypoints
    points: np.ndarray  # (N, 3) in the left camera, metres
    jacobians: np.ndarray  # (N, 3, 3) d point / d (x_left, y_left, x_right)
    reason: str = ""  # NOT_RECTIFIED or TOO_FEW_STEREO_POINTS when unusable
    detail: str = ""


def stereo_points(matches: MatchesMessage, rig: StereoCamera,
                  settings: VOSettings) -> StereoPoints:
    """Triangulate the stereo matches (frame 0 left, frame 1 right) whose rows agree within
    ``max_row_difference_px`` and whose disparity is at least ``min_disparity_px``."""
    left = np.asarray(matches.keypoints0, np.float64)
    right = np.asarray(matches.keypoints1, np.float64)
    count = len(left)
    rows, disparity = np.abs(left[:, 1] - right[:, 1]), left[:, 0] - right[:, 0]

    def unusable(reason: str, detail: str) -> StereoPoints:
        return StereoPoints(count, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)),
                            np.zeros((0, 3, 3)), reason, detail)

    if count and np.median(rows) > settings.max_row_difference_px:
        return unusable(NOT_RECTIFIED, (
            f"the stereo matches' rows differ by {np.median(rows):.1f} px (median), more than "
            f"max_row_difference_px = {settings.max_row_difference_px:g}: are the images "
            "rectified, and are these the pair's left and right cameras?"))
    usable = (rows <= settings.max_row_difference_px) & (disparity >= settings.min_disparity_px)
    if usable.sum() < settings.min_stereo_points:
        behind = int((disparity <= 0).sum())
        hint = (f"; {behind} have disparity <= 0: are left and right swapped?"
                if behind > count / 2 else "")
        return unusable(TOO_FEW_STEREO_POINTS, (
            f"{int(usable.sum())} of {count} stereo matches usable (rows within "
            f"{settings.max_row_difference_px:g} px, disparity >= "
            f"{settings.min_disparity_px:g} px), min_stereo_points = "
            f"{settings.min_stereo_points}{hint}"))
    points, jacobians = rig.triangulate(left[usable], right[usable])
    return StereoPoints(count, np.asarray(matches.indices0)[usable].astype(np.int64),
                        left[usable], points, jacobians)


# ----------------------------------------------------------------------------- one step

def _reprojection(points, rvec, tvec, k) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of ``points`` in the camera X1 = R X0 + t, their depth there, and the (2N, 6)
    Jacobian of the pixels by (rvec, tvec), rows x then y of each point."""
    pixels, jacobian = cv2.projectPoints(points, rvec, tvec, k, None)
    depth = points @ cv2.Rodrigues(rvec)[0][2] + tvec.ravel()[2]
    return pixels.reshape(-1, 2), depth, jacobian[:, :6]


def estimate_stereo_motion(points0: np.ndarray, jacobians0: np.ndarray, pixels1: np.ndarray,
                           camera: CameraModel, settings: VOSettings,
                           matches: int | None = None) -> StepResult:
    """Motion from (N, 3) triangulated points of frame 0 (left camera, with their
    triangulation Jacobians) and the (N, 2) left pixels of the same keypoints in frame 1:
    RANSAC PnP, then Gauss-Newton on the inliers, each residual weighted by its own noise
    (:func:`_residual_noise`), and re-selection of the inliers (reprojection error below
    ``threshold_px``, in front of camera 1) until the set settles.

    ``matches``: the sequential matches these N came from (the result's ``matches``; N is its
    ``stereo_points``); fewer than ``min_matches`` correspondences fail.
    """
    count = len(points0)
    matches = count if matches is None else matches
    if count < settings.min_matches:
        return StepResult(matches, reason=TOO_FEW_MATCHES, stereo_points=count, detail=(
            f"{count} of {matches} sequential matches start at a triangulated keypoint, "
            f"min_matches = {settings.min_matches}"))
    points0 = np.ascontiguousarray(points0, np.float64)
    pixels1 = np.ascontiguousarray(pixels1, np.float64)
    k = camera.K
    try:
        found, rvec, tvec, inliers = cv2.solvePnPRansac(
            points0, pixels1, k, None, iterationsCount=settings.max_iterations,
            reprojectionError=settings.threshold_px, confidence=settings.confidence,
            flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error as exc:  # degenerate point sets (e.g. all on one line)
        return StepResult(matches, reason=NO_MODEL, detail=f"solvePnPRansac: {exc}",
                          stereo_points=count)
    if not found or inliers is None or not np.isfinite(np.concatenate([rvec, tvec])).all():
        return StepResult(matches, reason=NO_MODEL, stereo_points=count)
    rvec, tvec = np.ravel(rvec).astype(np.float64), np.ravel(tvec).astype(np.float64)
    selected = np.zeros(count, bool)
    selected[inliers.ravel()] = True
    for _ in range(_REFINE_ROUNDS):
        if selected.sum() < 4:
            break
        rvec, tvec = _weighted_refinement(points0[selected], jacobians0[selected],
                                          pixels1[selected], rvec, tvec, k)
        projected, depth, _ = _reprojection(points0, rvec, tvec, k)
        # The plain pixel distance: gating in the residuals' own noise (which grows with the
        # step over the baseline) let wrong disparities in on bags/stereo_room (docs/vo.md).
        now = (np.linalg.norm(projected - pixels1, axis=1) < settings.threshold_px) & (depth > 0)
        if (now == selected).all():
            break
        selected = now
    inliers = int(selected.sum())
    if inliers < settings.min_inliers:
        return StepResult(matches, inliers, reason=TOO_FEW_INLIERS, stereo_points=count)
    covariance = pnp_covariance(rvec, tvec, points0[selected], jacobians0[selected], k,
                                settings.threshold_px)
    return StepResult(matches, inliers, _motion(rvec, tvec), covariance=covariance,
                      stereo_points=count)


def _motion(rvec, tvec) -> np.ndarray:
    """PnP gives X1 = R X0 + t; camera 1 in camera 0 is its inverse."""
    rotation = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    return make_pose(rotation.T, -rotation.T @ np.asarray(tvec, np.float64).ravel())


def _residual_noise(points0, jacobians0, rvec, tvec, k) -> np.ndarray:
    """(N, 2, 2) covariance of each reprojection residual in image 1 per unit keypoint noise:
    its own keypoint's (I) plus its point's, G G^T with G = d pixel_1 / d (the frame-0
    keypoints x_left, y_left, x_right that triangulated it)."""
    rotation = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    x, y, z = (points0 @ rotation.T + np.asarray(tvec, np.float64).ravel()).T
    by_point = np.zeros((len(points0), 2, 3))  # d pixel / d point in camera 1
    by_point[:, 0, 0], by_point[:, 0, 2] = k[0, 0] / z, -k[0, 0] * x / z ** 2
    by_point[:, 1, 1], by_point[:, 1, 2] = k[1, 1] / z, -k[1, 1] * y / z ** 2
    through_points = by_point @ rotation @ jacobians0
    return np.eye(2) + through_points @ through_points.transpose(0, 2, 1)


def _whitened(values: np.ndarray, spread: np.ndarray) -> np.ndarray:
    """(N, 2, ...) ``values`` times each point's L^T, L L^T = spread^-1: residuals (or their
    Jacobians) in units of their own noise."""
    factor = np.linalg.cholesky(np.linalg.inv(spread))
    return np.einsum("nba,nb...->na...", factor, values)


def _whitened_fit(points0, jacobians0, pixels1, rvec, tvec, k):
    """(whitened residuals (N, 2), whitened Jacobian (2N, 6)) of the fit at (rvec, tvec)."""
    projected, _, jacobian = _reprojection(points0, rvec, tvec, k)
    spread = _residual_noise(points0, jacobians0, rvec, tvec, k)
    return (_whitened(projected - pixels1, spread),
            _whitened(jacobian.reshape(len(points0), 2, 6), spread).reshape(-1, 6))


def _weighted_refinement(points0, jacobians0, pixels1, rvec, tvec, k, iterations=10):
    """Gauss-Newton on the residuals weighted by their own noise (:func:`_residual_noise`):
    near points, whose depth error shows on a long step, count less than their pixel."""
    for _ in range(iterations):
        residuals, jacobian = _whitened_fit(points0, jacobians0, pixels1, rvec, tvec, k)
        information = jacobian.T @ jacobian
        information += 1e-12 * max(np.trace(information), 1e-300) * np.eye(6)
        delta = -np.linalg.solve(information, jacobian.T @ residuals.ravel())
        rvec, tvec = rvec + delta[:3], tvec + delta[3:]
        if np.abs(delta).max() < 1e-12:
            break
    return rvec, tvec


def pnp_covariance(rvec, tvec, points0: np.ndarray, jacobians0: np.ndarray, k: np.ndarray,
                   noise_px: float, min_step_std: float = MIN_STEP_STD) -> np.ndarray:
    """6x6 covariance of the motion :func:`_motion` builds from the weighted PnP fit (rvec,
    tvec) to the inliers: (translation, rotation phi of exp(phi) R_motion), in camera 0.

    First order: noise_px^2 (J^T C^-1 J)^-1, J the reprojection Jacobian by (rvec, tvec) and
    C each residual's noise per unit keypoint noise (:func:`_residual_noise`: its keypoint's
    and its triangulated point's). Then at least ``min_step_std`` of the step's length in
    every direction of the translation.
    """
    _, jacobian = _whitened_fit(points0, jacobians0, np.zeros((len(points0), 2)), rvec, tvec, k)
    information = jacobian.T @ jacobian
    # A tiny ridge keeps a degenerate fit finite: its variances become huge.
    information += 1e-12 * max(np.trace(information), 1e-300) * np.eye(6)
    parameters = noise_px ** 2 * np.linalg.inv(information)

    nominal = _motion(rvec, tvec)
    step, columns = 1e-6, []
    base = np.concatenate([np.ravel(rvec), np.ravel(tvec)]).astype(np.float64)
    for axis in np.eye(6):
        moved = _motion(*np.split(base + step * axis, 2))
        phi = rotation_vector(moved[:3, :3] @ nominal[:3, :3].T)
        columns.append(np.concatenate([moved[:3, 3] - nominal[:3, 3], phi]) / step)
    mapping = np.stack(columns, axis=1)
    covariance = mapping @ parameters @ mapping.T
    floor = (min_step_std * np.linalg.norm(nominal[:3, 3])) ** 2
    covariance[:3, :3] += floor * np.eye(3)
    return (covariance + covariance.T) / 2


# ----------------------------------------------------------------------------- messages in

class StereoMatchesOdometry(MatchesOdometry):
    """Sequential matches of the left camera + the left:right stereo matches + both
    CameraInfos -> one metric :class:`~clidd_ros.vo.OdometryRecord` per sequential message.

    ``add_stereo`` keeps each stereo matches message (the newest ``STEREO_KEPT``, by the left
    image's stamp) until the sequential message that starts at that frame uses it; each one
    is counted in ``stereo_counts`` (STEREO_COUNTS). Never raises on a message.
    """

    def __init__(self, settings: VOSettings | None = None, kept: int = STEREO_KEPT):
        super().__init__(settings)
        self.rig: StereoCamera | None = None
        self.stereo_counts: Counter[str] = Counter({name: 0 for name in STEREO_COUNTS})
        self._kept = kept
        self._stereo: OrderedDict[int, MatchesMessage] = OrderedDict()
        self._calibrations: list = [None, None]  # (key, message) of the left, right camera

    def set_camera_info(self, msg) -> None:
        """The left camera's CameraInfo."""
        self._set_calibration(0, msg)

    def set_right_camera_info(self, msg) -> None:
        self._set_calibration(1, msg)

    def _set_calibration(self, side: int, msg) -> None:
        key = calibration_key(msg)
        if self._calibrations[side] is not None and self._calibrations[side][0] == key:
            return
        self._calibrations[side] = (key, msg)
        self.rig, self._camera, self._camera_error = None, None, ""
        if None in self._calibrations:
            return
        try:
            self.rig = StereoCamera.from_camera_infos(*(msg for _, msg in self._calibrations))
            self._camera = self.rig.camera
        except CameraError as exc:
            self._camera_error = str(exc)

    def add_stereo(self, msg) -> str:
        """Keep a stereo matches message; '' when kept, else why it is malformed."""
        self.stereo_counts["stereo_received"] += 1
        try:
            matches = decode_matches(msg)
        except AdapterError as exc:
            self.stereo_counts["stereo_malformed"] += 1
            return str(exc)
        key = stamp_ns(matches.stamp0)
        if self._stereo.pop(key, None) is not None:  # a repeat of that instant replaces it
            self.stereo_counts["stereo_unused"] += 1
        self._stereo[key] = matches
        while len(self._stereo) > self._kept:
            self._stereo.popitem(last=False)
            self.stereo_counts["stereo_unused"] += 1
        return ""

    def drain_stereo(self) -> int:
        """Forget the stereo matches still waiting (at stop), counted as unused."""
        waiting = len(self._stereo)
        self._stereo.clear()
        self.stereo_counts["stereo_unused"] += waiting
        return waiting

    def _step(self, matches: MatchesMessage) -> StepResult:
        count = len(matches.keypoints0)
        stereo = self._stereo.pop(stamp_ns(matches.stamp0), None)
        self.stereo_counts["stereo_used"] += int(stereo is not None)
        if self.rig is None:
            if self._camera_error:
                return self.vo.fail(BAD_CAMERA_INFO, count, self._camera_error)
            missing = " and ".join(side for side, calibration in zip(
                ("left", "right"), self._calibrations) if calibration is None)
            return self.vo.fail(NO_CAMERA_INFO, count, f"no {missing} camera_info yet")
        sec, nanosec = matches.stamp0
        if stereo is None:
            return self.vo.fail(NO_STEREO_MATCHES, count, (
                f"no stereo matches of frame 0 (stamp {sec}.{nanosec:09d}) arrived before its "
                "sequential matches"))
        if stereo.frame_id0 and matches.frame_id0 and stereo.frame_id0 != matches.frame_id0:
            return self.vo.fail(NO_STEREO_MATCHES, count, (
                f"the stereo matches at {sec}.{nanosec:09d} start in frame "
                f"{stereo.frame_id0!r}, the sequential ones in {matches.frame_id0!r}: not the "
                "same left camera"))
        points = stereo_points(stereo, self.rig, self.vo.settings)
        if points.reason:
            return self.vo.fail(points.reason, count, points.detail)
        _, in_sequential, in_stereo = np.intersect1d(
            np.asarray(matches.indices0, np.int64), points.indices, return_indices=True)
        offset = np.abs(matches.keypoints0[in_sequential] - points.pixels[in_stereo])
        if offset.size and offset.max() > 1e-3:
            return self.vo.fail(NO_STEREO_MATCHES, count, (
                f"the stereo and sequential matches at {sec}.{nanosec:09d} give the same "
                f"feature rows different keypoints (up to {offset.max():.1f} px): were they "
                "matched from different features messages of that frame?"))
        step = estimate_stereo_motion(points.points[in_stereo], points.jacobians[in_stereo],
                                      matches.keypoints1[in_sequential], self.rig.camera,
                                      self.vo.settings, count)
        return self.vo.apply(step)


def step_length_error_percent(motion: np.ndarray, truth: np.ndarray) -> float:
    """Signed error of a step's length in % of the true length (nan for a zero true step)."""
    true_length = float(np.linalg.norm(truth[:3, 3]))
    if true_length == 0:
        return math.nan
    return 100.0 * (float(np.linalg.norm(motion[:3, 3])) - true_length) / true_length
