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


# Measured on the shipped files (torch on a 2-core x86 CPU, 1024 keypoints, planar_flight
# frames 0 -> 8 at 320x240): dual-softmax matches, and the share of them within 3 px of the
# ground-truth homography. Keyed by the file's sha256 in the manifest, so that a re-shipped
# file has no row and fails until it is measured (the failure prints its figures).
MEASURED_ON_PLANAR_PAIR = {
    "007f48df87e754601fc09e73d6ad96b922995ca5e1a961f2c2954c0b57e947dd": ("A48", 689, 0.851),
    "331b1d2859e9ed690779fa41596c8702c49256160ac500a5dbe72ba03cdee8f2": ("N64", 677, 0.911),
    "e15e97773913f5cf2d600069cd94a726919d296349126188823712b1326e375e": ("T64", 694, 0.895),
    "de8493e2d210ef682eae18b81a0a35acdc0c9fb83bb4790fe0b52b904664796b": ("S64", 716, 0.884),
    "81da00cc72591cccd176672433e0e139a7b27f6edc5b1292dd31b8487e184565": ("M64", 720, 0.879),
    "e551de31f2c30a3e9f08a9db31cc39c2a6b8cb466aeb60091916233b235a914b": ("L64", 719, 0.910),
    "919ebe11593081d2eeb434e444da0886f244495d297f99477b8dd9e2e622f2f7": ("G128", 707, 0.887),
    "f4386f3daf9897a2b6cb1edfbc56ca5fe6d27a462c94486c5da68c71f77cb7f1": ("E128", 712, 0.893),
    "9dcaa8f79838a4bfdc7a74ccb4c173548efcea730c805d8a534c5fed85c34914": ("U128", 716, 0.901),
}


def _measured_row(variant: str, figures: str) -> tuple[int, float]:
    """(matches, share) recorded for the shipped file of ``variant``; AssertionError naming
    the figures to record when the file has no row (re-shipped since it was measured)."""
    sha256 = load_manifest()["variants"][variant]["sha256"]
    row = MEASURED_ON_PLANAR_PAIR.get(sha256)
    assert row is not None and row[0] == variant, (
        f"{variant} was re-shipped (sha256 {sha256}) after MEASURED_ON_PLANAR_PAIR was "
        f"measured: replace its row with this file's figures ({figures})")
    return row[1], row[2]


@pytest.mark.parametrize("variant", SHIPPED)
def test_shipped_variant_matches_a_ground_truth_pair(variant):
    """Floors with margin (15 % fewer matches, 7 points less correct) below the measured
    figures, for other CPUs' rounding."""
    correct, total = _matches(Extractor(variant, device="cpu"), *_planar_pair())
    figures = f"{total} matches, {correct / max(total, 1):.3f} within 3 px"
    print(f"{variant}: {figures}")
    matches, share_measured = _measured_row(variant, figures)
    assert total >= 0.85 * matches, (total, matches)
    assert correct / total >= share_measured - 0.07, (correct, total)


def test_a_reshipped_file_fails_until_its_row_is_updated(monkeypatch):
    shipped = {entry["sha256"]: variant for variant, entry in load_manifest()["variants"].items()}
    assert {sha256: row[0] for sha256, row in MEASURED_ON_PLANAR_PAIR.items()} == shipped
    a48 = load_manifest()["variants"]["A48"]["sha256"]
    monkeypatch.delitem(MEASURED_ON_PLANAR_PAIR, a48)  # as if A48.pt had been re-shipped
    with pytest.raises(AssertionError, match=r"A48 was re-shipped .*\(689 matches"):
        _measured_row("A48", "689 matches")
    assert _measured_row("M64", "-") == (720, 0.879)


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
