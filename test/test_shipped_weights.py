"""Every shipped weights file: listed, hash-checked, weights-only, and actually trained."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from bag_helpers import BAGS, read_topic

from clidd_ros import Extractor, match
from clidd_ros.model import VARIANTS
from clidd_ros.model.weights import (
    MANIFEST,
    WeightsError,
    load_manifest,
    sha256_of,
    shipped_path,
    shipped_state_dict,
)

SHIPPED = list(load_manifest()["variants"])


def test_manifest_lists_every_variant_with_provenance():
    manifest = json.loads(MANIFEST.read_text())
    assert set(manifest["variants"]) == set(VARIANTS)
    for variant, entry in manifest["variants"].items():
        assert shipped_path(variant).name == entry["file"]
        for key in ("sha256", "iterations", "wall_time_s", "machine", "final_losses",
                    "training_config", "training_data"):
            assert key in entry, (variant, key)
        assert entry["training_config"]["variant"] == variant


@pytest.mark.parametrize("variant", SHIPPED)
def test_shipped_file_matches_its_hash_and_loads_weights_only(variant):
    path = shipped_path(variant)
    assert sha256_of(path) == load_manifest()["variants"][variant]["sha256"]
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    assert shipped_state_dict(variant).keys() == state.keys()


def test_a_tampered_shipped_file_is_refused(tmp_path, monkeypatch):
    import clidd_ros.model.weights as weights

    copy = tmp_path / "A48.pt"
    data = bytearray(shipped_path("A48").read_bytes())
    data[len(data) // 2] ^= 0xFF
    copy.write_bytes(bytes(data))
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(WeightsError, match="sha256 mismatch"):
        Extractor("A48", device="cpu")


def _matches(extractor, image0, image1, homography, tolerance=3.0) -> tuple[int, int]:
    """(correct, all) dual-softmax matches; correct: within ``tolerance`` px of the truth."""
    f0, f1 = extractor(image0), extractor(image1)
    assert f0.descriptors.shape[1] == f1.descriptors.shape[1] == extractor.descriptor_dim
    idx0, idx1, _ = match(f0.descriptors, f1.descriptors)
    if len(idx0) == 0:
        return 0, 0
    points = cv2.perspectiveTransform(f0.keypoints[idx0][None].astype(np.float64),
                                      homography)[0]
    return int((np.linalg.norm(points - f1.keypoints[idx1], axis=1) < tolerance).sum()), \
        len(idx0)


def _planar_pair():
    """Frames 0 and 8 of the committed planar_flight bag and the ground-truth H (0 -> 8)."""
    images = read_topic(BAGS / "planar_flight", "/camera/image_mono")
    truth = read_topic(BAGS / "planar_flight", "/ground_truth/homography_to_first")
    to_first = np.asarray(truth[8][1].data, np.float64).reshape(3, 3)
    frame = lambda i: np.asarray(images[i][1].data, np.uint8).reshape(  # noqa: E731
        images[i][1].height, images[i][1].width)
    return frame(0), frame(8), np.linalg.inv(to_first)


# Measured on the shipped files (CPU, 1024 keypoints, planar_flight frames 0 -> 8 at 320x240):
# dual-softmax matches, and the share of them within 3 px of the ground-truth homography.
MEASURED_ON_PLANAR_PAIR = {"A48": (683, 0.846), "N64": (704, 0.898), "T64": (709, 0.873),
                           "S64": (713, 0.886), "M64": (724, 0.856), "L64": (725, 0.884),
                           "G128": (711, 0.879), "E128": (721, 0.874), "U128": (710, 0.887)}


@pytest.mark.parametrize("variant", SHIPPED)
def test_shipped_variant_matches_a_ground_truth_pair(variant):
    """Floors with margin (15 % fewer matches, 7 points less correct) below the measured
    figures, for other CPUs' rounding; a re-shipped file updates its row."""
    matches, share_measured = MEASURED_ON_PLANAR_PAIR[variant]
    correct, total = _matches(Extractor(variant, device="cpu"), *_planar_pair())
    print(f"{variant}: {total} matches, {correct / max(total, 1):.1%} within 3 px")
    assert total >= 0.85 * matches, (total, matches)
    assert correct / total >= share_measured - 0.07, (correct, total)


def test_trained_a48_beats_random_init_on_a_ground_truth_pair():
    image0, image1, homography = _planar_pair()
    trained, _ = _matches(Extractor("A48", device="cpu"), image0, image1, homography)
    torch.manual_seed(0)
    random_init, _ = _matches(Extractor("A48", weights="random", device="cpu"), image0, image1,
                              homography)
    assert trained > 300 and trained > 3 * max(random_init, 1), (trained, random_init)


def test_trained_a48_beats_random_init_on_a_validation_photo(shared_dir):
    from clidd_ros.evaluation.homography import synthetic_pairs

    pair = synthetic_pairs(shared_dir / "data/images/val", seed=0)[3]
    trained, _ = _matches(Extractor("A48", device="cpu"), pair.image0, pair.image1,
                          pair.homography)
    torch.manual_seed(0)
    random_init, _ = _matches(Extractor("A48", weights="random", device="cpu"), pair.image0,
                              pair.image1, pair.homography)
    assert trained > 100 and trained > 3 * max(random_init, 1), (trained, random_init)
