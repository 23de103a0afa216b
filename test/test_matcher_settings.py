"""Matcher settings measured on real pairs (evaluation/matchers.py, `clidd-eval pose --matchers`,
`clidd-train record --matchers`) and `method: auto`, which matches each variant with them."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from clidd_ros import pipeline
from clidd_ros.evaluation.matchers import REFERENCE, choose_settings, parse_spec, spec_of
from clidd_ros.evaluation.pose import pose_auc
from clidd_ros.matching import match
from clidd_ros.model.weights import load_manifest, sha256_of
from clidd_ros.pipeline import FrameMatcher, MatchSettings
from clidd_ros.tools import train_cli

REPO = Path(__file__).resolve().parents[1]


def test_specs_read_back_and_bad_ones_are_named():
    assert parse_spec("dual_softmax") == REFERENCE
    assert parse_spec("mnn") == MatchSettings("mnn", 20.0, 0.0, 0.0)
    assert parse_spec("mnn:ratio=0.9:threshold=0.5") == MatchSettings("mnn", 20.0, 0.5, 0.9)
    for spec in ("mnn", "mnn:ratio=0.95", "dual_softmax:temperature=10:threshold=0.1"):
        assert spec_of(parse_spec(spec)) == spec
    for bad, words in (("nearest", "not one of"), ("mnn:ratio", "NAME=VALUE"),
                       ("mnn:gamma=1", "NAME=VALUE"), ("mnn:ratio=x", "must be a number"),
                       ("dual_softmax:temperature=0", "temperature must be > 0"),
                       ("auto", "not one of")):
        with pytest.raises(ValueError, match=words):
            parse_spec(bad)


def _row(variant: str, spec: str, errors: dict, sha: str = "ab" * 32) -> dict:
    settings = parse_spec(spec)
    return {"method": f"CLIDD-{variant} [{spec}]", "matcher": spec_of(settings),
            "match_settings": asdict(settings), "variant": variant, "keypoints": "subpixel",
            "weights_sha256": sha,
            "AUC@10": pose_auc(np.array(list(errors.values())), (10,))["AUC@10"],
            "pairs_detail": [{"scene": s, "pair": [a, b], "error_deg": e, "matches": 1,
                              "inliers": 1} for (s, a, b), e in errors.items()]}


def _errors(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    keys = [(s, f"{i}.jpg", f"{i + 1}.jpg") for s in ("a", "b", "c") for i in range(30)]
    return {k: float(rng.uniform(0.5, 25)) for k in keys}


def test_the_reference_stays_unless_a_setting_is_better_beyond_the_noise():
    base = _errors()
    rng = np.random.default_rng(1)
    noisy = {k: e * float(rng.uniform(0.9, 1.1)) for k, e in base.items()}  # inside the noise
    better = {k: e * 0.6 for k, e in base.items()}  # better on every pair of every scene
    one_scene = {k: e * (0.2 if k[0] == "a" else 1.1) for k, e in base.items()}
    rows = [_row("A48", "dual_softmax", base), _row("A48", "mnn", noisy),
            _row("A48", "dual_softmax:temperature=10", one_scene),
            _row("M64", "dual_softmax", base), _row("M64", "mnn", noisy),
            _row("M64", "mnn:ratio=0.95", better)]
    choices = choose_settings(rows, draws=500)
    assert choices["A48"]["spec"] == "dual_softmax"  # noise, and a gain one scene makes alone
    assert choices["A48"]["settings"] == asdict(REFERENCE)
    worst = choices["A48"]["others"]["dual_softmax:temperature=10"]["worst_left_out"]
    assert worst["scene"] == "a" and worst["delta_AUC@10"] < 0
    assert choices["M64"]["spec"] == "mnn:ratio=0.95"
    assert choices["M64"]["others"]["mnn:ratio=0.95"]["interval"][0] > 0
    assert choices["M64"]["reference"] == {"spec": "dual_softmax",
                                           "AUC@10": rows[3]["AUC@10"]}
    # a variant measured without the reference setting is not chosen for
    assert "G128" not in choose_settings([_row("G128", "mnn", better)], draws=100)


def test_auto_matches_each_variant_with_its_recorded_settings(monkeypatch):
    rng = np.random.default_rng(0)
    d0 = rng.normal(size=(300, 48)).astype(np.float32)
    d1 = (d0 + 0.3 * rng.normal(size=d0.shape)).astype(np.float32)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    recorded = {"A48": MatchSettings("mnn", 20.0, 0.0, 0.9)}
    monkeypatch.setattr(pipeline, "_measured_matchers", lambda: recorded)
    auto = MatchSettings()
    assert auto.method == "auto" and auto.problem() is None
    assert auto.resolved("A48") == recorded["A48"]
    # a variant without a record: dual-softmax with the values given
    assert auto.resolved("M64") == MatchSettings("dual_softmax", 20.0, 0.01, 0.0)
    assert MatchSettings(threshold=0.2).resolved("M64").threshold == 0.2
    assert MatchSettings("mnn").resolved("A48").ratio == 0.0  # explicit settings stay
    idx0, idx1, _ = auto.resolved("A48").match(d0, d1)
    expected = match(d0, d1, method="mnn", threshold=0.0, ratio=0.9)
    np.testing.assert_array_equal(idx0, expected[0])
    np.testing.assert_array_equal(idx1, expected[1])
    with pytest.raises(ValueError, match="resolved per variant"):
        auto.match(d0, d1)
    assert MatchSettings("nearest").problem() == \
        "method 'nearest' is not one of dual_softmax, mnn, auto"
    assert FrameMatcher(auto).last_used is None


def test_shipped_manifest_records_are_read_as_settings():
    """Every matcher record in the shipped manifest resolves to exactly its settings."""
    pipeline._measured_matchers.cache_clear()
    for variant, entry in load_manifest()["variants"].items():
        if "matcher" in entry:
            settings = MatchSettings(**entry["matcher"]["settings"])
            assert settings.problem(allow_auto=False) is None
            assert MatchSettings().resolved(variant) == settings
            assert entry["matcher"]["weights_sha256"] == entry["sha256"]


@pytest.mark.shared
def test_matchers_measured_on_real_pairs_and_recorded_for_the_shipped_file(shared_dir,
                                                                          tmp_path):
    """`clidd-eval pose --matchers` detects once and scores each setting; `clidd-train
    record --matchers` keeps the rows of the shipped file only."""
    out = tmp_path / "eval"
    run = subprocess.run(
        [sys.executable, "-m", "clidd_ros.tools.eval_cli", "pose", "--root",
         str(shared_dir / "data/realval/pose/middlebury_dino"), "--variant", "A48",
         "--matchers", "mnn,dual_softmax,dual_softmax:threshold=0.2", "--threads", "1",
         "--max-keypoints", "512", "--no-progress", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, env={**os.environ, "CLIDD_CPU_BACKEND": "torch"})
    assert run.returncode == 0, run.stderr
    rows = json.loads((out / "results.json").read_text())
    assert [r["matcher"] for r in rows] == ["mnn", "dual_softmax", "dual_softmax:threshold=0.2"]
    assert len({r["seconds_per_image"] for r in rows}) == 1  # one detection for all three
    strict, loose = rows[2], rows[1]
    assert strict["matches"] < loose["matches"]  # a higher probability threshold keeps fewer
    weights = tmp_path / "weights"
    weights.mkdir()
    shipped = REPO / "clidd_ros/weights/A48.pt"
    (weights / "A48.pt").write_bytes(shipped.read_bytes())
    (weights / "manifest.json").write_text(json.dumps({"variants": {
        "A48": {"file": "A48.pt", "sha256": sha256_of(shipped)},
        "M64": {"file": "M64.pt", "sha256": "00" * 32}}}))
    assert train_cli.main(["record", "--matchers", str(out / "results.json"),
                           "--weights-dir", str(weights)]) == 0
    manifest = json.loads((weights / "manifest.json").read_text())["variants"]
    record = manifest["A48"]["matcher"]
    assert record["weights_sha256"] == sha256_of(shipped)
    assert record["spec"] in {r["matcher"] for r in rows}
    assert set(record["others"]) == {"mnn", "dual_softmax:threshold=0.2"}
    assert record["results"] == "results.json" and "--matchers" in record["protocol"]
    assert "matcher" not in manifest["M64"]  # no rows of its file
