"""Write the seed corpus (fuzz/corpus/{image,pointcloud}) from messages our own code builds.

    python fuzz/make_corpus.py      (deterministic: the same files every run)

Seeds are CDR-serialised as in a bag; image seeds carry targets.py's selector byte.
File names are the sha1 of the content, as libFuzzer names what it adds.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
from targets import IMAGE_TYPES, POINTCLOUD_TYPE, TYPESTORE

import msg_adapters as ma

CORPUS = Path(__file__).resolve().parent / "corpus"
Header = TYPESTORE.types["std_msgs/msg/Header"]
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]
Image, CompressedImage = (TYPESTORE.types[name] for name in IMAGE_TYPES)
PointCloud2 = TYPESTORE.types[POINTCLOUD_TYPE]
PointField = TYPESTORE.types["sensor_msgs/msg/PointField"]


def header(sec: int) -> object:
    return Header(stamp=Time(sec=sec, nanosec=250_000_000), frame_id="camera")


def image_seeds(rng) -> list[bytes]:
    seeds = []
    for encoding, shape, dtype in [("mono8", (6, 5), np.uint8), ("mono16", (4, 4), np.uint16),
                                   ("rgb8", (3, 4, 3), np.uint8), ("bgra8", (2, 3, 4), np.uint8),
                                   ("bayer_rggb8", (4, 4), np.uint8),
                                   ("yuv422", (2, 4, 2), np.uint8), ("32FC1", (3, 3), np.float32)]:
        pixels = (rng.random(shape) * 200).astype(dtype)
        msg = ma.numpy_to_image(pixels, encoding, header(1), msg_cls=Image)
        seeds.append(b"\x00" + bytes(TYPESTORE.serialize_cdr(msg, IMAGE_TYPES[0])))
    for image_format, extension, pixels in [
            ("png", ".png", (rng.random((5, 6)) * 255).astype(np.uint8)),
            ("rgb8; png compressed bgr8", ".png", (rng.random((4, 4, 3)) * 255).astype(np.uint8)),
            ("mono16; png compressed mono16", ".png",
             (rng.random((3, 5)) * 65535).astype(np.uint16)),
            ("jpeg", ".jpg", (rng.random((8, 8, 3)) * 255).astype(np.uint8))]:
        data = np.frombuffer(cv2.imencode(extension, pixels)[1].tobytes(), np.uint8)
        msg = CompressedImage(header=header(2), format=image_format, data=data)
        seeds.append(b"\x01" + bytes(TYPESTORE.serialize_cdr(msg, IMAGE_TYPES[1])))
    return seeds


def pointcloud_seeds(rng) -> list[bytes]:
    seeds = []
    for count, dim, encoding in [(3, 4, "float32"), (2, 8, "int8"), (0, 4, "float32")]:
        descriptors = rng.standard_normal((count, dim)).astype(np.float32)
        descriptors /= np.maximum(np.linalg.norm(descriptors, axis=1, keepdims=True), 1e-6)
        msg = ma.features_to_pointcloud2(
            (rng.random((count, 2)) * 50).astype(np.float32), rng.random(count), descriptors,
            header(3), "A48", encoding, msg_cls=PointCloud2, field_cls=PointField)
        seeds.append(bytes(TYPESTORE.serialize_cdr(msg, POINTCLOUD_TYPE)))
    for count in (3, 0):
        msg = ma.matches_to_pointcloud2(
            rng.random((count, 2)) * 50, rng.random((count, 2)) * 50, rng.random(count),
            np.arange(count), np.arange(count)[::-1], header(3), header(4), msg_cls=PointCloud2,
            field_cls=PointField)
        seeds.append(bytes(TYPESTORE.serialize_cdr(msg, POINTCLOUD_TYPE)))
    return seeds


def main() -> None:
    rng = np.random.default_rng(10)
    for name, seeds in (("image", image_seeds(rng)), ("pointcloud", pointcloud_seeds(rng))):
        folder = CORPUS / name
        folder.mkdir(parents=True, exist_ok=True)
        for seed in seeds:
            (folder / hashlib.sha1(seed).hexdigest()).write_bytes(seed)
        print(f"{folder}: {len(seeds)} seeds, {sum(map(len, seeds))} bytes")


if __name__ == "__main__":
    main()
