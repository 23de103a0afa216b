"""The shipping rule (training/shipping.py, `clidd-train ship|record`): a candidate replaces a
shipped file only when its real-pair gain is beyond the noise, and the manifest records only
figures measured on the very file it describes."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from bag_helpers import write_room_sequence

from clidd_ros.evaluation.compare import auc_of_draws, paired_comparison, stratified_draws
from clidd_ros.evaluation.pose import pose_auc
from clidd_ros.model.weights import WEIGHTS_DIR, sha256_of
from clidd_ros.tools import ship_cli, train_cli

REPO = Path(__file__).resolve().parents[1]


def test_auc_of_draws_is_pose_auc():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 40))
        errors = [rng.uniform(0, 30, n), np.round(rng.uniform(0, 12, n)),
                  np.full(n, 180.0)][int(rng.integers(3))]
        for threshold in (5, 10, 20):
            assert auc_of_draws(errors[None], threshold)[0] == pytest.approx(
                pose_auc(errors, (threshold,))[f"AUC@{threshold}"], abs=1e-9)


def test_stratified_draws_keep_each_scene_and_its_count():
    scenes = ["a"] * 5 + ["b"] * 3 + ["c"]
    index = stratified_draws(scenes, 500, seed=1)
    assert index.shape == (500, 9)
    drawn = np.array(scenes)[index]
    assert (drawn[:, :5] == "a").all() and (drawn[:, 5:8] == "b").all()
    assert (drawn[:, 8] == "c").all()
    assert len(np.unique(index[:, :5])) == 5  # every pair of a scene can be drawn
    np.testing.assert_array_equal(index, stratified_draws(scenes, 500, seed=1))


def _row(errors: dict[tuple[str, str, str], float], sha: str) -> dict:
    return {"method": "CLIDD-M64 (M64.pt)", "matcher": "mnn", "keypoints": "subpixel",
            "weights_sha256": sha,
            "AUC@10": pose_auc(np.array(list(errors.values())), (10,))["AUC@10"],
            "pairs_detail": [{"scene": s, "pair": [a, b], "error_deg": e, "matches": 1,
                              "inliers": 1} for (s, a, b), e in errors.items()]}


def test_paired_comparison_of_a_one_scene_gain():
    rng = np.random.default_rng(0)
    keys = [(scene, f"{i}.jpg", f"{i + 1}.jpg") for scene in ("a", "b", "c") for i in range(30)]
    base = {k: float(rng.uniform(0.5, 20)) for k in keys}
    # better on scene a only, by a lot: the gain is real overall, but scene a carries it
    better = {k: e * (0.3 if k[0] == "a" else 1.0) for k, e in base.items()}
    result = paired_comparison(_row(base, "0" * 64), _row(better, "1" * 64), draws=500)
    assert result.delta > 0 and result.low > 0
    assert result.per_scene["b"] == result.per_scene["c"] == 0
    assert result.worst_left_out[0] == "a"
    # pairs that differ between the rows cannot be paired
    with pytest.raises(ValueError, match="same pairs"):
        paired_comparison(_row(base, "0" * 64), _row(dict(list(better.items())[1:]), "1" * 64))


def _perturbed(source: Path, target: Path, scale: float, seed: int = 0) -> Path:
    """``source``'s weights with Gaussian noise of ``scale`` times each tensor's spread."""
    generator = torch.Generator().manual_seed(seed)
    state = torch.load(source, weights_only=True)
    noisy = {}
    for key, value in state.items():
        if value.is_floating_point() and value.numel() > 1:
            spread = value.float().std().item() or 1.0
            value = (value.float() + scale * spread * torch.randn(
                value.shape, generator=generator)).to(value.dtype)
        noisy[key] = value
    target.parent.mkdir(parents=True, exist_ok=True)
    torch.save(noisy, target)
    return target


def _weights_dir(tmp_path: Path, shipped: Path) -> Path:
    """A shipped-weights folder holding ``shipped`` as A48.pt, with its manifest entry."""
    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "A48.pt").write_bytes(shipped.read_bytes())
    (folder / "manifest.json").write_text(json.dumps({"variants": {"A48": {
        "file": "A48.pt", "sha256": sha256_of(folder / "A48.pt"), "iterations": 7}}}))
    return folder


def _candidate_run(tmp_path: Path, weights: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    candidate = run / "A48.pt"
    candidate.write_bytes(weights.read_bytes())
    (run / "summary.json").write_text(json.dumps({
        "iterations": 10, "wall_time_s": 5.0, "machine": "x86_64 1 threads",
        "final_losses": {}, "config": {"variant": "A48"}, "data": [],
        "init": {"path": "weights/A48.pt", "sha256": "ab" * 32}}))
    return candidate


def _measure(shared_dir: Path, tmp_path: Path, shipped: Path, candidate: Path) -> Path:
    """clidd-eval pose of both files in one call, on two real scenes (35 pairs)."""
    root = tmp_path / "pose"
    root.mkdir()
    for scene in ("middlebury_dino", "strecha_fountain_p11"):
        (root / scene).symlink_to(shared_dir / "data/realval/pose" / scene)
    out = tmp_path / "eval"
    subprocess.run([sys.executable, "-m", "clidd_ros.tools.eval_cli", "pose", "--root",
                    str(root), "--variant", "A48", "--variant", "A48", "--weights",
                    str(shipped), "--weights", str(candidate), "--threads", "1",
                    "--out", str(out)], check=True, cwd=REPO, capture_output=True,
                   env={**os.environ, "CLIDD_CPU_BACKEND": "torch"})
    return out / "results.json"


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.shared
def test_ship_refuses_the_shipped_file_with_noise_and_ships_a_genuinely_better_one(
        shared_dir, tmp_path, capsys):
    real = WEIGHTS_DIR / "A48.pt"
    # 1. The shipped A48 with its weights perturbed by noise: a change inside the noise.
    noisy = _perturbed(real, tmp_path / "noisy" / "A48.pt", scale=0.02)
    weights_dir = _weights_dir(tmp_path, real)
    candidate = _candidate_run(tmp_path, noisy)
    pose = _measure(shared_dir, tmp_path, weights_dir / "A48.pt", candidate)
    before = _snapshot(weights_dir)
    argv = ["ship", "--variant", "A48", "--candidate", str(candidate), "--real-pose", str(pose),
            "--weights-dir", str(weights_dir), "--draws", "1000"]
    assert train_cli.main(argv) == 1
    out = capsys.readouterr()
    assert "refused: the 5th percentile of the AUC@10 change" in out.out
    assert "not shipped" in out.err
    assert _snapshot(weights_dir) == before  # byte-identical file and manifest
    # --force ships it anyway, with a reason, which the manifest keeps
    with pytest.raises(SystemExit) as refused:
        ship_cli.main([*argv, "--force"])
    assert refused.value.code == 2 and "--force needs --reason" in capsys.readouterr().err
    assert train_cli.main([*argv, "--force", "--reason", "kept for a test"]) == 0
    entry = json.loads((weights_dir / "manifest.json").read_text())["variants"]["A48"]
    assert entry["sha256"] == sha256_of(candidate)
    assert entry["selection"]["forced_reason"] == "kept for a test"
    assert entry["selection"]["passed"] is False and entry["selection"]["failures"]

    # 2. A genuinely better file: the real A48 against a badly damaged "shipped" one.
    tmp_better = tmp_path / "better"
    tmp_better.mkdir()
    damaged = _perturbed(real, tmp_better / "damaged" / "A48.pt", scale=0.6)
    weights_dir = _weights_dir(tmp_better, damaged)
    candidate = _candidate_run(tmp_better, real)
    pose = _measure(shared_dir, tmp_better, weights_dir / "A48.pt", candidate)
    capsys.readouterr()
    assert train_cli.main(["ship", "--variant", "A48", "--candidate", str(candidate),
                           "--real-pose", str(pose), "--weights-dir", str(weights_dir),
                           "--draws", "1000"]) == 0
    assert "ships: every test passed" in capsys.readouterr().out
    assert (weights_dir / "A48.pt").read_bytes() == real.read_bytes()
    entry = json.loads((weights_dir / "manifest.json").read_text())["variants"]["A48"]
    selection = entry["selection"]
    assert selection["passed"] and selection["interval"][0] > 0
    assert selection["forced_reason"] is None
    pose_metrics = entry["real_metrics"]["pose"]
    low, high = pose_metrics["AUC@10_interval"]
    assert low <= pose_metrics["AUC@10"] <= high
    assert pose_metrics["candidates_measured"] == 2  # the damaged file and this one
    assert entry["fine_tuned_from"] == {"sha256": "ab" * 32, "path": "weights/A48.pt"}


def test_ship_needs_rows_of_both_files_and_an_evd_that_does_not_fall(tmp_path, capsys):
    shipped = tmp_path / "shipped.pt"
    shipped.write_bytes(b"shipped weights")
    weights_dir = _weights_dir(tmp_path, shipped)
    candidate = _candidate_run(tmp_path, tmp_path / "shipped.pt")
    candidate.write_bytes(b"candidate weights")
    shipped_sha, candidate_sha = sha256_of(weights_dir / "A48.pt"), sha256_of(candidate)
    keys = [(s, f"{i}.jpg", f"{i + 1}.jpg") for s in ("a", "b") for i in range(40)]
    base = {k: 2.0 + (i % 7) for i, k in enumerate(keys)}
    pose = tmp_path / "pose.json"
    argv = ["ship", "--variant", "A48", "--candidate", str(candidate), "--real-pose",
            str(pose), "--weights-dir", str(weights_dir), "--draws", "300"]
    # only the candidate measured: never compare against anything else
    pose.write_text(json.dumps([_row({k: e / 3 for k, e in base.items()}, candidate_sha)]))
    assert train_cli.main(argv) == 2
    assert "no subpixel MNN row for the shipped A48" in capsys.readouterr().err
    rows = [_row(base, shipped_sha), _row({k: e / 3 for k, e in base.items()}, candidate_sha)]
    for row in rows:
        row["method"] = "CLIDD-A48 (A48.pt)"
    pose.write_text(json.dumps(rows))
    evd = tmp_path / "evd.json"
    evd.write_text(json.dumps([
        {"method": "CLIDD-A48 (A48.pt)", "matcher": "mnn", "keypoints": "subpixel",
         "weights_sha256": shipped_sha, "MHA@3": 21.4},
        {"method": "CLIDD-A48 (A48.pt)", "matcher": "mnn", "keypoints": "subpixel",
         "weights_sha256": candidate_sha, "MHA@3": 14.3}]))
    before = _snapshot(weights_dir)
    assert train_cli.main([*argv, "--real-homography", str(evd)]) == 1
    assert "refused: EVD MHA@3 falls 21.4 -> 14.3" in capsys.readouterr().out
    assert _snapshot(weights_dir) == before
    assert train_cli.main(argv) == 0  # the pose gain alone passes without EVD results
    assert (weights_dir / "A48.pt").read_bytes() == b"candidate weights"


def test_record_attaches_metrics_only_to_the_measured_file_and_counts_candidates(tmp_path):
    shipped = tmp_path / "shipped.pt"
    shipped.write_bytes(b"shipped weights")
    weights_dir = _weights_dir(tmp_path, shipped)
    sha = sha256_of(weights_dir / "A48.pt")
    keys = [(s, f"{i}.jpg", f"{i + 1}.jpg") for s in ("a", "b") for i in range(10)]
    row = _row({k: 1.0 + i for i, k in enumerate(keys)}, sha)
    row["method"] = "CLIDD-A48"
    other = {**row, "weights_sha256": "00" * 32, "AUC@10": 1.0}
    integer = {**row, "keypoints": "integer", "AUC@10": 2.0}
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps([other, integer, row]))
    val = tmp_path / "val.json"
    val.write_text(json.dumps([
        {"method": "CLIDD-A48", "keypoints": "subpixel", "weights_sha256": "00" * 32,
         "MHA@3": 1.0},  # another file of the same name: not this one's figures
        {"method": "CLIDD-A48", "keypoints": "subpixel", "MHA@3": 2.0},  # names no file
        {"method": "CLIDD-A48", "keypoints": "subpixel", "weights_sha256": sha, "MHA@3": 99.0,
         "corner_errors": [1.0]}]))
    table = tmp_path / "results" / "shipped.md"
    assert train_cli.main(["record", "A48", "--real-pose", str(pose), "--metrics", str(val),
                           "--weights-dir", str(weights_dir), "--table", str(table)]) == 0
    entry = json.loads((weights_dir / "manifest.json").read_text())["variants"]["A48"]
    recorded = entry["real_metrics"]["pose"]
    assert recorded["AUC@10"] == row["AUC@10"] and "interval" in recorded["protocol"]
    assert recorded["candidates_measured"] == 2  # this file and the other one
    assert entry["metrics"] == {"MHA@3": 99.0}
    low, high = recorded["AUC@10_interval"]
    assert f"| A48 | {row['AUC@10']:.1f} | {low:.1f} – {high:.1f} | 2 |  | 7 | 0.0 |" \
        in table.read_text()
    # Recording the same file again keeps its paired figures against variants not measured
    # in this call (what variant: auto weighs).
    manifest = json.loads((weights_dir / "manifest.json").read_text())
    versus = {"N64": {"sha256": "11" * 32, "delta": 1.5, "interval": [0.5, 2.5]}}
    manifest["variants"]["A48"]["real_metrics"]["pose"]["versus"] = versus
    (weights_dir / "manifest.json").write_text(json.dumps(manifest))
    assert train_cli.main(["record", "A48", "--real-pose", str(pose),
                           "--weights-dir", str(weights_dir)]) == 0
    entry = json.loads((weights_dir / "manifest.json").read_text())["variants"]["A48"]
    assert entry["real_metrics"]["pose"]["versus"] == versus


def test_a_shipped_entry_records_its_run_and_never_inherits_the_old_files_figures(tmp_path):
    shipped = tmp_path / "shipped.pt"
    shipped.write_bytes(b"shipped weights")
    weights_dir = _weights_dir(tmp_path, shipped)
    shipped_sha = sha256_of(weights_dir / "A48.pt")
    manifest = json.loads((weights_dir / "manifest.json").read_text())
    manifest["variants"]["A48"].update({"wall_time_s": 3000.1, "metrics": {"MHA@3": 90.0},
                                        "metrics_protocol": "old"})
    (weights_dir / "manifest.json").write_text(json.dumps(manifest))
    candidate = _candidate_run(tmp_path, shipped)
    candidate.write_bytes(b"fine-tuned weights")
    summary = json.loads((candidate.parent / "summary.json").read_text())
    data = [{"file": "cache/a.npz", "sha256": "cd" * 32, "images_sha256": "ef" * 32}]
    summary.update({"data": data, "init": {"path": "x/A48.pt", "sha256": shipped_sha},
                    "weights": {"averaged": candidate.name, "decay": 0.999,
                                "last_step": "A48_last.pt"}})
    (candidate.parent / "summary.json").write_text(json.dumps(summary))
    keys = [(s, f"{i}.jpg", f"{i + 1}.jpg") for s in ("a", "b") for i in range(40)]
    base = {k: 2.0 + (i % 7) for i, k in enumerate(keys)}
    rows = [_row(base, shipped_sha), _row({k: e / 3 for k, e in base.items()},
                                          sha256_of(candidate))]
    for row in rows:
        row["method"] = "CLIDD-A48 (A48.pt)"
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps(rows))
    assert train_cli.main(["ship", "--variant", "A48", "--candidate", str(candidate),
                           "--real-pose", str(pose), "--weights-dir", str(weights_dir),
                           "--draws", "300"]) == 0
    entry = json.loads((weights_dir / "manifest.json").read_text())["variants"]["A48"]
    assert entry["training_data"] == {"caches": data}
    # what it was fine-tuned from, with what that file had cost
    assert entry["fine_tuned_from"] == {"sha256": shipped_sha, "iterations": 7,
                                        "wall_time_s": 3000.1}
    assert entry["weight_average"] == {"decay": 0.999, "file_shipped": "average"}
    assert "metrics" not in entry  # the old file's synthetic figures are not this file's
    assert entry["real_metrics"]["pose"]["AUC@10"] == rows[1]["AUC@10"]


def test_ship_vetoes_a_candidate_worse_beyond_the_noise_on_the_cycle_sequences(tmp_path,
                                                                              capsys):
    """Real `clidd-eval cycles` results of the shipped A48 and of a damaged copy on the rendered
    room: however good its pose rows, the damaged file is refused for its rotation cycles,
    and the real file, as the candidate against the damaged one, passes that test."""
    real = WEIGHTS_DIR / "A48.pt"
    damaged = _perturbed(real, tmp_path / "damaged" / "A48.pt", scale=0.6)
    sequence = write_room_sequence(tmp_path / "sequences" / "room", 8)
    cycles = tmp_path / "cycles"
    subprocess.run([sys.executable, "-m", "clidd_ros.tools.eval_cli", "cycles", "--root",
                    str(sequence), "--variant", "A48", "--variant", "A48", "--weights",
                    str(real), "--weights", str(damaged), "--max-span", "4", "--threads", "1",
                    "--out", str(cycles)], check=True, cwd=REPO, capture_output=True,
                   env={**os.environ, "CLIDD_CPU_BACKEND": "torch"})
    for shipped, better in ((real, damaged), (damaged, real)):
        case = tmp_path / f"ship_{better.parent.name}"
        case.mkdir()
        weights_dir = _weights_dir(case, shipped)
        candidate = _candidate_run(case, better)
        keys = [(s, f"{i}.jpg", f"{i + 1}.jpg") for s in ("a", "b") for i in range(40)]
        base = {k: 2.0 + (i % 7) for i, k in enumerate(keys)}
        pose = case / "pose.json"  # a clear pose gain: only the cycles can refuse
        pose.write_text(json.dumps([_row(base, sha256_of(shipped)),
                                    _row({k: e / 3 for k, e in base.items()},
                                         sha256_of(candidate))]))
        before = _snapshot(weights_dir)
        code = train_cli.main(["ship", "--variant", "A48", "--candidate", str(candidate),
                               "--real-pose", str(pose), "--cycles",
                               str(cycles / "results.json"), "--weights-dir",
                               str(weights_dir), "--draws", "300"])
        out = capsys.readouterr().out
        assert "room: median rotation cycle error" in out
        if better is damaged:
            assert code == 1
            assert "refused: on room the median rotation cycle error rises" in out
            assert _snapshot(weights_dir) == before
        else:
            assert code == 0, out
            selection = json.loads((weights_dir / "manifest.json").read_text())[
                "variants"]["A48"]["selection"]
            change = selection["cycle_median_change_deg"]["room"]
            assert change["change"] < 0 and change["interval"][1] < 0
