"""Maintainers' tool: copy trained weights from run folders into clidd_ros/weights/ and
(re)write manifest.json with hashes, training provenance and validation metrics.

  python -m clidd_ros.tools.ship_weights RUNS_DIR [--metrics results.json] [VARIANT ...]
      [--real-pose results.json] [--real-homography results.json] [--keypoints MODE]
  python -m clidd_ros.tools.ship_weights --metrics-only --real-pose ... [VARIANT ...]

Real-pair metrics (``clidd-eval pose`` / ``clidd-eval homography`` results) are recorded for
a variant only from rows whose ``weights_sha256`` is the shipped file's: figures can never
be attached to weights they were not measured on. Only rows of the ``--keypoints`` mode
(sub-pixel, the extractor's default) and the MNN matcher are read.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from ..evaluation.methods import row_keypoints
from ..evaluation.pose import LEAVE_ONE_OUT, row_leave_one_scene_out
from ..model.config import VARIANTS
from ..model.weights import MANIFEST, WEIGHTS_DIR, sha256_of, shipped_path

REAL_POSE_PROTOCOL = ("clidd-eval pose --root ../shared/data/realval/pose: 185 real pairs "
                      "of 6 calibrated scenes, 2048 {keypoints} keypoints, MNN, essential matrix "
                      "USAC_MAGSAC at 1 px / focal, error = max(rotation, translation "
                      "direction), failure = 180 deg, AUC in %")
REAL_HOMOGRAPHY_PROTOCOL = ("clidd-eval homography --root ../shared/data/realval/homography: "
                            "14 extreme-viewpoint planar pairs (EVD), 2048 {keypoints} "
                            "keypoints, MNN, "
                            "USAC_MAGSAC 3 px, MHA@t = % of pairs with mean corner error <= t")
POSE_KEYS = ("AUC@5", "AUC@10", "AUC@20", "median_error_deg", "matches", "inliers", "pairs")
HOMOGRAPHY_KEYS = ("MHA@1", "MHA@3", "MHA@5", "MHA@10", "precision@3", "matches", "inliers",
                   "pairs")


def training_data(summary: dict) -> dict:
    """Where a run's training crops came from: the cache records kept with the run, else
    those of the cache files its config names (when they are still there)."""
    if summary.get("data"):
        return {"caches": summary["data"]}
    from ..training.teacher import cache_provenance

    files = [f for f in str(summary.get("config", {}).get("cache", "")).split(",") if f]
    if files and all(Path(f).is_file() for f in files):
        return {"caches": [cache_provenance(f) for f in files],
                "note": "read from the cache files named in the run's config when shipping"}
    return {"note": "not recorded: the run predates provenance records and its cache "
                    "files are gone", "caches": files}


def _real_rows(path: Path | None, keys: tuple[str, ...], keypoints: str) -> dict[str, dict]:
    """clidd-eval pose/homography CLIDD rows with MNN and ``keypoints`` positions ->
    {weights sha256: metrics}."""
    if path is None:
        return {}
    found = {}
    for row in json.loads(path.read_text()):
        if row_keypoints(row) != keypoints or row.get("matcher", "mnn") != "mnn" \
                or not row.get("weights_sha256"):
            continue
        metrics = {k: row[k] for k in keys if k in row}
        if "scenes" in row:
            metrics["per_scene_AUC@10"] = {n: s["AUC@10"] for n, s in row["scenes"].items()}
        left_out = row_leave_one_scene_out(row)
        if left_out:  # pose rows
            metrics[LEAVE_ONE_OUT] = left_out
        found[row["weights_sha256"]] = metrics
    return found


def _metrics_by_variant(paths: list[Path], keypoints: str) -> dict[str, dict]:
    """clidd-eval results.json rows of the shipped files ('CLIDD-<V>', no weights file or
    size cap named) with ``keypoints`` positions -> {V: metrics}."""
    found = {}
    for path in paths:
        for row in json.loads(path.read_text()):
            name, *qualifiers = row["method"].split()
            if row_keypoints(row) == keypoints \
                    and set(qualifiers) <= {"integer", "subpixel"}:
                found[name.removeprefix("CLIDD-")] = {k: v for k, v in row.items() if k not in (
                    "method", "keypoints", "corner_errors")}
    return found


def _origin(init: dict, previous: dict, sha256: str) -> dict:
    """What a fine-tuned file started from, with what those weights had cost when they are
    the entry it replaces."""
    if previous.get("sha256") == sha256 and "fine_tuned_from" in previous:
        return previous["fine_tuned_from"]  # the same file shipped again (with metrics)
    if previous.get("sha256") == init["sha256"]:
        return {"sha256": init["sha256"], **{k: previous[k] for k in (
            "iterations", "wall_time_s", "fine_tuned_from") if k in previous}}
    return {"sha256": init["sha256"], "path": init["path"]}


def _record_real(entry: dict, real: dict) -> bool:
    """Attach the real-pair rows measured on this entry's file; True if any was."""
    recorded = False
    for kind, (rows, protocol) in real.items():
        if entry.get("sha256") in rows:
            entry.setdefault("real_metrics", {})[kind] = {**rows[entry["sha256"]],
                                                          "protocol": protocol}
            recorded = True
    return recorded


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ship_weights", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="?", default=None,
                        help="folder holding one run folder per variant")
    parser.add_argument("variants", nargs="*", default=None)
    parser.add_argument("--metrics-only", action="store_true",
                        help="copy no weights: only record the metrics of the shipped files")
    parser.add_argument("--real-pose", type=Path, default=None,
                        help="clidd-eval pose results.json (real pose pairs)")
    parser.add_argument("--real-homography", type=Path, default=None,
                        help="clidd-eval homography results.json (real planar pairs)")
    parser.add_argument("--metrics", type=Path, action="append", default=[],
                        help="clidd-eval results.json with validation rows")
    parser.add_argument("--keypoints", choices=("subpixel", "integer"), default="subpixel",
                        help="read the rows of this keypoint mode (default: %(default)s, the "
                             "extractor's)")
    parser.add_argument("--eval-protocol", default="clidd-eval on ../shared/data/images/val: "
                        "62 synthetic homography pairs, 640x480, 1024 {keypoints} keypoints, "
                        "MNN, USAC_MAGSAC, seed 0")
    args = parser.parse_args(argv)
    if args.metrics_only and args.runs is not None and args.runs.name in VARIANTS:
        args.variants, args.runs = [args.runs.name, *args.variants], None
    if args.runs is None and not args.metrics_only:
        parser.error("give RUNS_DIR, or --metrics-only")
    manifest = json.loads(MANIFEST.read_text()) if MANIFEST.is_file() else {"variants": {}}
    metrics = _metrics_by_variant(args.metrics, args.keypoints)
    mode = {"keypoints": "sub-pixel" if args.keypoints == "subpixel" else "integer"}
    eval_protocol = args.eval_protocol.format(**mode)
    real = {"pose": (_real_rows(args.real_pose, POSE_KEYS, args.keypoints),
                     REAL_POSE_PROTOCOL.format(**mode)),
            "homography": (_real_rows(args.real_homography, HOMOGRAPHY_KEYS, args.keypoints),
                           REAL_HOMOGRAPHY_PROTOCOL.format(**mode))}
    for variant in args.variants or list(VARIANTS):
        if args.metrics_only:
            entry = manifest["variants"].get(variant)
            if entry is None:
                continue
            if _record_real(entry, real):
                print(f"recorded real-pair metrics of {variant}")
            if variant in metrics:  # rows named CLIDD-<V>: measured on the shipped file
                entry["metrics"] = metrics[variant]
                entry["metrics_protocol"] = eval_protocol
                print(f"recorded validation metrics of {variant}")
            continue
        run = args.runs / variant
        exported = run / f"{variant}.pt"
        if not exported.is_file():
            print(f"skip {variant}: {exported} not found", file=sys.stderr)
            continue
        summary = json.loads((run / "summary.json").read_text())
        WEIGHTS_DIR.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(exported, shipped_path(variant))
        entry = {
            "file": shipped_path(variant).name,
            "sha256": sha256_of(shipped_path(variant)),
            "storage": "float16 state dict (official key layout), loaded as float32",
            "iterations": summary["iterations"],
            "wall_time_s": summary["wall_time_s"],
            "machine": summary["machine"],
            "final_losses": summary["final_losses"],
            "training_config": summary["config"],
            "training_data": training_data(summary),
        }
        previous = manifest["variants"].get(variant, {})
        if "init" in summary:
            entry["fine_tuned_from"] = _origin(summary["init"], previous, entry["sha256"])
        if variant in metrics:
            entry["metrics"] = metrics[variant]
            entry["metrics_protocol"] = eval_protocol
        elif "metrics" in previous and previous.get("sha256") == entry["sha256"]:
            # only the figures of this very file; new weights wait for their own
            entry["metrics"] = previous["metrics"]
            entry["metrics_protocol"] = previous.get("metrics_protocol")
        if previous.get("sha256") == entry["sha256"] and "real_metrics" in previous:
            entry["real_metrics"] = previous["real_metrics"]
        _record_real(entry, real)
        manifest["variants"][variant] = entry
        print(f"shipped {variant}: {entry['sha256'][:12]} ({summary['iterations']} iterations)")
    manifest["variants"] = {v: manifest["variants"][v] for v in VARIANTS
                            if v in manifest["variants"]}
    MANIFEST.write_text(json.dumps(manifest, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
