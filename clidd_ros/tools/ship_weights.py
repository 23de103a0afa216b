"""Maintainers' tool: copy trained weights from run folders into clidd_ros/weights/ and
(re)write manifest.json with hashes, training provenance and validation metrics.

  python -m clidd_ros.tools.ship_weights RUNS_DIR [--metrics results.json] [VARIANT ...]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from ..model.config import VARIANTS
from ..model.weights import MANIFEST, WEIGHTS_DIR, sha256_of, shipped_path

TRAIN_DATA = ("../shared/data/images/train (444 real photographs; val never used); "
              "teacher ALIKED-N32 outputs cached on 256x256 crops")


def _metrics_by_variant(paths: list[Path]) -> dict[str, dict]:
    """clidd-eval results.json rows named 'CLIDD-<V>...' -> {V: metrics}."""
    found = {}
    for path in paths:
        for row in json.loads(path.read_text()):
            name = row["method"]
            if name.startswith("CLIDD-") and " " not in name:  # default settings rows only
                variant = name.removeprefix("CLIDD-")
                found[variant] = {k: v for k, v in row.items() if k != "method"}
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ship_weights", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, help="folder holding one run folder per variant")
    parser.add_argument("variants", nargs="*", default=None)
    parser.add_argument("--metrics", type=Path, action="append", default=[],
                        help="clidd-eval results.json with validation rows")
    parser.add_argument("--eval-protocol", default="clidd-eval on ../shared/data/images/val: "
                        "62 synthetic homography pairs, 640x480, 1024 keypoints, MNN, "
                        "USAC_MAGSAC, seed 0")
    args = parser.parse_args(argv)
    manifest = json.loads(MANIFEST.read_text()) if MANIFEST.is_file() else {"variants": {}}
    metrics = _metrics_by_variant(args.metrics)
    for variant in args.variants or list(VARIANTS):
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
            "training_data": TRAIN_DATA,
        }
        previous = manifest["variants"].get(variant, {})
        if "init" in summary:
            entry["fine_tuned_from"] = _origin(summary["init"], previous, entry["sha256"])
        if variant in metrics:
            entry["metrics"] = metrics[variant]
            entry["metrics_protocol"] = args.eval_protocol
        elif "metrics" in previous:
            entry["metrics"] = previous["metrics"]
            entry["metrics_protocol"] = previous.get("metrics_protocol")
        manifest["variants"][variant] = entry
        print(f"shipped {variant}: {entry['sha256'][:12]} ({summary['iterations']} iterations)")
    manifest["variants"] = {v: manifest["variants"][v] for v in VARIANTS
                            if v in manifest["variants"]}
    MANIFEST.write_text(json.dumps(manifest, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
