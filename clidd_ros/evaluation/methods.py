"""Feature methods compared side by side: CLIDD variants, ORB, SIFT and ALIKED (kornia).

Each method is a callable ``rgb uint8 (H, W, 3) -> (keypoints (N, 2) float32, descriptors)``
plus the matcher it is evaluated with.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..matching import match

SHARED_TEACHERS = Path(__file__).resolve().parents[2].parent / "shared/weights/teacher"


MATCHERS = ("mnn", "dual_softmax")


@dataclass
class Method:
    name: str
    detect: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    binary: bool = False  # Hamming-distance descriptors (ORB)
    matcher: str = "mnn"  # for float descriptors; binary ones are always matched by MNN
    weights_sha256: str | None = None  # the CLIDD weights evaluated (results name them)
    keypoints: str | None = None  # CLIDD rows: "subpixel" (the default) or "integer"
    variant: str | None = None  # CLIDD rows: the variant

    def match(self, desc0: np.ndarray, desc1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mutual nearest neighbours (the default protocol) or dual-softmax (the paper's
        matcher, temperature 20, threshold 0.01) on unit float descriptors."""
        if len(desc0) == 0 or len(desc1) == 0:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        if self.binary:
            matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
            found = matcher.match(desc0, desc1)
            return (np.array([m.queryIdx for m in found], np.int64),
                    np.array([m.trainIdx for m in found], np.int64))
        if self.matcher == "dual_softmax":
            idx0, idx1, _ = match(desc0, desc1, method="dual_softmax")
        else:
            idx0, idx1, _ = match(desc0, desc1, method="mnn", threshold=0.0)
        return idx0, idx1


def clidd_method(variant: str, weights=None, max_keypoints: int = 1024, **kwargs) -> Method:
    from ..extractor import Extractor

    # torch, the reference, unless asked: evaluations do not depend on which engine is faster
    kwargs.setdefault("backend", "torch")
    extractor = Extractor(variant, weights=weights, device="cpu", max_keypoints=max_keypoints,
                          **kwargs)

    def detect(rgb):
        features = extractor(rgb)
        return features.keypoints, features.descriptors

    label = f"CLIDD-{variant}"
    if weights is not None:
        label += f" ({Path(str(weights)).name})"
    if not extractor.subpixel:
        label += " integer"
    if kwargs.get("max_image_size"):
        label += f" max {kwargs['max_image_size']} px"
    return Method(label, detect, weights_sha256=extractor.weights_sha256(),
                  keypoints=keypoint_mode(extractor.subpixel), variant=variant)


def keypoint_mode(subpixel: bool) -> str:
    return "subpixel" if subpixel else "integer"


def row_keypoints(row: dict) -> str | None:
    """"subpixel" or "integer" for a CLIDD result row, None for other methods. Rows written
    before the field (until 2026-12-22, integer keypoints by default) tell it by their name."""
    if not row["method"].startswith("CLIDD-"):
        return None
    return row.get("keypoints") or keypoint_mode("subpixel" in row["method"].split())


def opencv_method(name: str, max_keypoints: int = 1024) -> Method:
    if name == "ORB":
        detector = cv2.ORB_create(nfeatures=max_keypoints)
    elif name == "SIFT":
        detector = cv2.SIFT_create(nfeatures=max_keypoints)
    else:
        raise ValueError(f"unknown OpenCV method {name!r}")

    def detect(rgb):
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        keypoints, descriptors = detector.detectAndCompute(gray, None)
        points = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
        if descriptors is None:
            descriptors = np.zeros((0, 32 if name == "ORB" else 128),
                                   np.uint8 if name == "ORB" else np.float32)
        if name == "SIFT":
            descriptors = descriptors / np.maximum(
                np.linalg.norm(descriptors, axis=1, keepdims=True), 1e-12)
        return points[:max_keypoints], descriptors[:max_keypoints]

    return Method(name, detect, binary=name == "ORB")


def aliked_method(model_name: str, max_keypoints: int = 1024,
                  weights_dir: Path = SHARED_TEACHERS) -> Method:
    """ALIKED from kornia with the official weights (a baseline; never a run-time dependency)."""
    import torch

    from ..training.teacher import load_aliked

    model = load_aliked(weights_dir / f"{model_name}.pth", model_name, max_keypoints)

    @torch.inference_mode()
    def detect(rgb):
        tensor = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0
        features = model(tensor)[0]
        return features.keypoints.numpy().astype(np.float32), features.descriptors.numpy()

    return Method(model_name.upper().replace("ALIKED-", "ALIKED-"), detect)
