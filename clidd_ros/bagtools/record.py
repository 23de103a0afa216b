"""`clidd-bag record --images`: a folder of images or a video file -> a rosbag2 MCAP bag.

Images are read in file-name order (OpenCV, unchanged bit depth), a video frame by frame.
Stamps are ``start + k / rate``, or with ``stamps="filenames"`` the file names read as
seconds (TUM style, e.g. 1311868169.163498.png). A camera YAML adds a CameraInfo per frame.

Both recorders (this one and ``record --topics``) name their partial folder at start and save
an MCAP chunk at least every :data:`SAVE_SECONDS`, so that a killed recorder loses at most
that much and `clidd-bag recover` makes a bag of the rest.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from msg_adapters import AdapterError, numpy_to_image

from ..bagio import BagError, BagWriter
from ..bagio import messages as m

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")
ENCODINGS = ("auto", "mono8", "rgb8", "bgr8", "mono16")
CODECS = ("jpeg", "png")
DEFAULT_RATE_HZ = 10.0
SAVE_SECONDS = 1.0  # what a killed recorder may lose; each save is an fsync


@dataclass(frozen=True)
class RecordOptions:
    topic: str = "/camera/image_raw"
    encoding: str = "auto"
    compressed: str | None = None  # None = raw Image, else "jpeg" / "png"
    jpeg_quality: int = 90
    rate_hz: float | None = None  # None: camera YAML rate_hz, the video's FPS, or 10 Hz
    stamps: str = "rate"  # "rate" or "filenames"
    start_time_s: float | None = None  # None: now
    frame_id: str = "camera"
    camera_info: str | None = None  # path of a camera YAML
    max_frames: int | None = None


def camera_info_topic(image_topic: str) -> str:
    """The CameraInfo topic beside an image topic: /ns/image_raw -> /ns/camera_info."""
    parent = image_topic.rstrip("/").rsplit("/", 1)[0]
    if image_topic.endswith("/compressed"):
        parent = parent.rsplit("/", 1)[0]
    return f"{parent}/camera_info"


def announce_partial(bag: BagWriter, log: Callable[[str], None]) -> None:
    """Where the data is until the bag is closed, and what to do with it after a crash."""
    log(f"writing into {bag.partial} until the bag is closed; if this process is killed, "
        f"`clidd-bag recover {bag.partial}` makes {bag.path} of it")


def _frames_from_folder(folder: Path) -> Iterator[tuple[str, np.ndarray]]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise BagError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
    for path in files:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise BagError(f"{path}: OpenCV cannot read this image")
        yield path.stem, image


def _frames_from_video(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise BagError(f"{path}: OpenCV cannot open this file as a video")
    try:
        index = 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            yield str(index), frame
            index += 1
        if index == 0:
            raise BagError(f"{path}: the video has no readable frames")
    finally:
        capture.release()


def _video_fps(path: Path) -> float | None:
    capture = cv2.VideoCapture(str(path))
    fps = capture.get(cv2.CAP_PROP_FPS) if capture.isOpened() else 0.0
    capture.release()
    return fps if fps and np.isfinite(fps) and fps > 0 else None


def _convert(image: np.ndarray, encoding: str) -> tuple[np.ndarray, str]:
    """OpenCV's BGR / gray array -> (pixels, ROS encoding) as requested."""
    colour = image.ndim == 3
    if colour and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if encoding == "auto":
        encoding = ("rgb8" if colour else "mono16" if image.dtype == np.uint16 else "mono8")
    if image.dtype == np.uint16 and encoding != "mono16":
        image = cv2.convertScaleAbs(image, alpha=1.0 / 257.0)
    if encoding == "mono16":
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if colour else image
        return (gray if gray.dtype == np.uint16 else gray.astype(np.uint16) * 257), encoding
    if encoding == "mono8":
        return (cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if colour else image), encoding
    bgr = image if colour else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return (cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if encoding == "rgb8" else bgr), encoding


def _compress(pixels: np.ndarray, encoding: str, codec: str, quality: int, head):
    if encoding == "mono16":
        raise BagError("compressed recording needs 8-bit images; use --encoding mono8 or rgb8")
    rgb = cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB) if encoding == "bgr8" else pixels
    return m.compressed_image(rgb, head, codec, quality)


def record_images(source: str | Path, output: str | Path, options: RecordOptions,
                  overwrite: bool = False,
                  log: Callable[[str], None] = print) -> dict[str, int]:
    """Write the frames of ``source`` to the bag ``output``; returns messages per topic."""
    source = Path(source)
    if options.encoding not in ENCODINGS:
        raise BagError(f"encoding {options.encoding!r} is not one of {', '.join(ENCODINGS)}")
    if options.compressed not in (None, *CODECS):
        raise BagError(f"compression {options.compressed!r} is not one of {', '.join(CODECS)}")
    if options.stamps not in ("rate", "filenames"):
        raise BagError(f"stamps must be 'rate' or 'filenames', got {options.stamps!r}")
    if not source.exists():
        raise BagError(f"{source}: no such folder or video file")
    intrinsics = m.load_intrinsics(options.camera_info) if options.camera_info else None
    rate = options.rate_hz or (intrinsics.rate_hz if intrinsics else None) or \
        (None if source.is_dir() else _video_fps(source)) or DEFAULT_RATE_HZ
    if rate <= 0:
        raise BagError(f"rate must be positive, got {rate}")
    if options.stamps == "filenames" and not source.is_dir():
        raise BagError("--stamps filenames needs a folder of images, not a video")
    frames = _frames_from_folder(source) if source.is_dir() else _frames_from_video(source)
    start_s = time.time() if options.start_time_s is None else options.start_time_s
    msgtype = "sensor_msgs/msg/CompressedImage" if options.compressed else \
        "sensor_msgs/msg/Image"
    image_cls = m.TYPES["sensor_msgs/msg/Image"]
    with BagWriter(output, overwrite=overwrite, custom_data={"recorded_from": source.name},
                   chunk_seconds=SAVE_SECONDS) as bag:
        announce_partial(bag, log)
        image_conn = bag.add_topic(options.topic, msgtype)
        info_conn = (bag.add_topic(camera_info_topic(options.topic),
                                   "sensor_msgs/msg/CameraInfo") if intrinsics else None)
        for index, (name, image) in enumerate(frames):
            if options.max_frames is not None and index >= options.max_frames:
                break
            stamp_ns = _stamp_ns(name, index, start_s, rate, options.stamps)
            pixels, encoding = _convert(image, options.encoding)
            if intrinsics and pixels.shape[:2] != (intrinsics.height, intrinsics.width):
                raise BagError(f"{source}: frame {name} is {pixels.shape[1]}x{pixels.shape[0]} "
                               f"but the camera YAML says {intrinsics.width}x"
                               f"{intrinsics.height}")
            head = m.header(stamp_ns, options.frame_id)
            if options.compressed:
                msg = _compress(pixels, encoding, options.compressed, options.jpeg_quality, head)
            else:
                try:
                    msg = numpy_to_image(pixels, encoding, head, msg_cls=image_cls)
                except AdapterError as exc:
                    raise BagError(f"{source}: frame {name}: {exc}") from exc
            bag.write_message(image_conn, stamp_ns, msg)
            if info_conn is not None:
                bag.write_message(info_conn, stamp_ns, m.camera_info(intrinsics, head))
        return dict(bag.counts)


def _stamp_ns(name: str, index: int, start_s: float, rate: float, stamps: str) -> int:
    if stamps == "filenames":
        try:
            seconds = float(name)
        except ValueError as exc:
            raise BagError(f"--stamps filenames: the file name {name!r} is not a time in "
                           "seconds") from exc
        return round(seconds * 1e9)
    return round(start_s * 1e9) + round(index * 1e9 / rate)
