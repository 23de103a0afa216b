"""Camera rigs, ROS-free: which frames of several cameras belong to one time instant, and one
batched forward pass for the images of such a set.

* :func:`parse_cameras`, :func:`parse_pairs` - the ``cameras`` / ``pairs`` parameters checked,
  with an error that names what is wrong (an empty list, a duplicate, a bad name, a pair
  naming an unknown camera).
* :class:`RigSync` - frames (camera, stamp, item) -> :class:`FrameSet`: the frames whose
  stamps lie within ``slop`` seconds of a set's first frame, one per camera. A set is
  complete when every camera has a frame in it; it leaves incomplete ("unsynced") when it can
  no longer complete or after ``timeout`` seconds.
* :func:`batch_input`, :func:`extract_batch` - the images of a set through
  :meth:`~clidd_ros.extractor.Extractor.extract_tensor` as one (B, 3, H, W) batch per network
  size, giving per image the Features a single-image call gives (same keypoints, the same
  descriptors to float tolerance; test/test_rig.py).

Times: stamps are seconds (header stamps); ``now`` / ``arrived`` are the caller's clock
(``time.monotonic()`` in the nodes), used only for ``timeout``.
"""
from __future__ import annotations

import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .extractor import Extractor, Features, _lap

DEFAULT_CAMERAS = ("",)  # one camera on the node's own `image` / `features` topics
# One ROS name token: the camera's topics are `<name>/image`, `<name>/features`, and a pair's
# `<a>/<b>/matches`, which stays unambiguous only without further slashes.
NAME = re.compile(r"[A-Za-z][A-Za-z0-9]*(_[A-Za-z0-9]+)*")


class RigError(ValueError):
    """A ``cameras`` / ``pairs`` value that cannot describe a rig; the text says why."""


def parse_cameras(values: Sequence[str], parameter: str = "cameras") -> tuple[str, ...]:
    """The camera names in order; ``[""]`` is the default single camera (the node's own
    topics). RigError for an empty list, an empty name among others, a name that is not one
    ROS name token (letters, digits, single underscores, starting with a letter), or a name
    given twice."""
    names = tuple(str(v) for v in values)
    if names == DEFAULT_CAMERAS:
        return names
    if not names:
        raise RigError(f'{parameter} is empty: give at least one camera name (or [""] for one '
                       "camera on the node's own topics)")
    if "" in names:
        raise RigError(f'{parameter}={list(names)}: an empty name ("" = the node\'s own '
                       "topics) is only allowed alone")
    bad = [name for name in names if not NAME.fullmatch(name)]
    if bad:
        raise RigError(f"{parameter}: {', '.join(map(repr, bad))} is not a camera name (one ROS "
                       "name token: a letter, then letters, digits and single underscores)")
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise RigError(f"{parameter}: {', '.join(map(repr, twice))} given more than once")
    return names


def parse_pairs(values: Sequence[str], cameras: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """``["cam0:cam1", ...]`` -> ((cam0, cam1), ...); empty entries are skipped (``[""]`` =
    no pairs). RigError for an entry that is not two names joined by one colon, a camera that
    is not in ``cameras``, a camera paired with itself, or a pair given twice (either way
    round: b:a gives the same matches as a:b, swapped)."""
    pairs: list[tuple[str, str]] = []
    for entry in (str(v) for v in values):
        if not entry:
            continue
        parts = entry.split(":")
        if len(parts) != 2 or not all(parts):
            raise RigError(f"pairs: {entry!r} is not of the form CAMERA:CAMERA")
        unknown = [name for name in parts if name not in cameras]
        if unknown:
            raise RigError(f"pairs: {entry!r} names {', '.join(map(repr, unknown))}, which is "
                           f"not among cameras {list(cameras)}")
        if parts[0] == parts[1]:
            raise RigError(f"pairs: {entry!r} pairs a camera with itself (for matches between "
                           "its consecutive frames use sequential: true)")
        pair = (parts[0], parts[1])
        if pair in pairs or pair[::-1] in pairs:
            raise RigError(f"pairs: {entry!r} is given twice")
        pairs.append(pair)
    return tuple(pairs)


@dataclass
class Frame:
    camera: str
    stamp: float  # header stamp, seconds
    item: Any  # what the caller synchronises (a message)
    arrived: float  # caller's clock when it arrived


@dataclass
class FrameSet:
    """The frames of one time instant, by camera in the rig's camera order."""

    stamp: float  # the stamp of its first frame; the others lie within slop of it
    frames: dict[str, Frame] = field(default_factory=dict)
    complete: bool = False

    @property
    def opened(self) -> float:
        return min(frame.arrived for frame in self.frames.values())

    def __len__(self) -> int:
        return len(self.frames)


class RigSync:
    """Approximate time synchronisation of N cameras into sets (see the module docstring).

    ``add`` files a frame into the open set whose first stamp is nearest within ``slop`` and
    that has no frame of its camera yet, or opens a new set. Sets leave, in stamp order:

    * complete, as soon as every camera has a frame in it;
    * incomplete, once every camera missing from it has delivered a frame more than ``slop``
      after it (a camera's frames arrive in stamp order, so the missing one will not come);
    * incomplete, ``timeout`` seconds after their first frame arrived (:meth:`expire`);
    * incomplete, the oldest, when more than ``max_open`` sets are open;
    * incomplete, all of them, at :meth:`drain` (the caller stops).

    Every frame added leaves in exactly one set: nothing is discarded here.
    """

    def __init__(self, cameras: Sequence[str], slop: float, timeout: float,
                 max_open: int = 8):
        if not cameras:
            raise RigError("a rig needs at least one camera")
        if not slop >= 0 or not timeout > 0 or max_open < 1:
            raise RigError(f"need slop >= 0, timeout > 0 and max_open >= 1, got slop={slop}, "
                           f"timeout={timeout}, max_open={max_open}")
        self.cameras = tuple(cameras)
        self.slop = float(slop)
        self.timeout = float(timeout)
        self.max_open = int(max_open)
        self._open: list[FrameSet] = []  # in stamp order
        self._newest = dict.fromkeys(self.cameras, -np.inf)

    @property
    def waiting(self) -> int:
        """Frames in open sets."""
        return sum(len(s) for s in self._open)

    def add(self, camera: str, stamp: float, item, arrived: float | None = None
            ) -> list[FrameSet]:
        """File one frame; the sets that leave because of it, oldest first."""
        if camera not in self._newest:
            raise RigError(f"camera {camera!r} is not one of {list(self.cameras)}")
        arrived = time.monotonic() if arrived is None else arrived
        frame = Frame(camera, float(stamp), item, arrived)
        self._newest[camera] = max(self._newest[camera], frame.stamp)
        candidates = [s for s in self._open
                      if camera not in s.frames and abs(s.stamp - frame.stamp) <= self.slop]
        if candidates:
            target = min(candidates, key=lambda s: abs(s.stamp - frame.stamp))
            target.frames[camera] = frame
        else:
            target = FrameSet(frame.stamp, {camera: frame})
            self._open.append(target)
            self._open.sort(key=lambda s: s.stamp)
        left = []
        for frame_set in list(self._open):
            if len(frame_set) == len(self.cameras):
                frame_set.complete = True
                left.append(frame_set)
            elif all(self._newest[c] > frame_set.stamp + self.slop
                     for c in self.cameras if c not in frame_set.frames):
                left.append(frame_set)
        while len(self._open) - len(left) > self.max_open:
            left.append(next(s for s in self._open if s not in left))
        return self._leave(left)

    def expire(self, now: float | None = None) -> list[FrameSet]:
        """The open sets whose first frame arrived ``timeout`` seconds or more before ``now``."""
        now = time.monotonic() if now is None else now
        return self._leave([s for s in self._open if now - s.opened >= self.timeout])

    def drain(self) -> list[FrameSet]:
        """Every open set (the caller stops: they will never be completed)."""
        return self._leave(list(self._open))

    def _leave(self, sets: list[FrameSet]) -> list[FrameSet]:
        order = {camera: k for k, camera in enumerate(self.cameras)}
        for frame_set in sets:
            self._open.remove(frame_set)
            frame_set.frames = dict(sorted(frame_set.frames.items(), key=lambda kv: order[kv[0]]))
        return sorted(sets, key=lambda s: s.stamp)


@dataclass
class BatchInput:
    """One image ready for a batch: (1, 3, h, w) at network size on the extractor's device."""

    tensor: torch.Tensor
    image_size: tuple[int, int]  # (height, width) of the input image


@torch.inference_mode()
def batch_input(extractor: Extractor, image: np.ndarray) -> BatchInput:
    """What the single-image path feeds the network (``Extractor.__call__``: validation, [0, 1]
    scaling, the same antialiased resize to the network size); ValueError for an image the
    extractor refuses (dtype, layout, too small)."""
    tensor = extractor.network_tensor(image)
    height, width = image.shape[:2]
    return BatchInput(tensor, (int(height), int(width)))


@dataclass
class BatchResult:
    features: list[Features]  # in input order
    batch_sizes: list[int]  # one per extract_tensor call (one per network size)
    total_ms: float  # wall time of the whole set


@torch.inference_mode()
def extract_batch(extractor: Extractor, inputs: Sequence[BatchInput]) -> BatchResult:
    """Features of every input, one ``extract_tensor`` call per network size (in the order
    the sizes first appear). Keypoints are mapped back to input pixels as in the single-image
    path; ``timings_ms`` of each has ``batch`` (its size group's call) and ``total`` (the
    whole set: what each image waited)."""
    if not inputs:
        return BatchResult([], [], 0.0)
    start = time.perf_counter()
    groups: dict[tuple[int, int], list[int]] = {}
    for index, item in enumerate(inputs):
        groups.setdefault(tuple(item.tensor.shape[-2:]), []).append(index)
    features: list[Features | None] = [None] * len(inputs)
    for (net_h, net_w), members in groups.items():
        t = time.perf_counter()
        batch = torch.cat([inputs[i].tensor for i in members])
        outputs = extractor.extract_tensor(batch)
        batch_ms = _lap(t, extractor.device)
        for index, (keypoints, scores, descriptors) in zip(members, outputs, strict=True):
            height, width = inputs[index].image_size
            scale = keypoints.new_tensor([width / net_w, height / net_h])
            keypoints = (keypoints + 0.5) * scale - 0.5
            features[index] = Features(
                keypoints=keypoints.float().cpu().numpy().reshape(-1, 2),
                scores=scores.float().cpu().numpy().reshape(-1),
                descriptors=descriptors.float().cpu().numpy().reshape(
                    -1, extractor.descriptor_dim),
                image_size=(height, width), timings_ms={"batch": batch_ms})
    total_ms = _lap(start, extractor.device)
    for item in features:
        item.timings_ms["total"] = total_ms
    return BatchResult(features, [len(m) for m in groups.values()], total_ms)


__all__ = ["DEFAULT_CAMERAS", "BatchInput", "BatchResult", "Frame", "FrameSet", "RigError",
           "RigSync", "batch_input", "extract_batch", "parse_cameras", "parse_pairs"]
