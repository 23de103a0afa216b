"""docs/realval/auc_vs_fps_shipped.png: real-pair AUC@10 of each shipped file against its
variant's extraction FPS, from the `clidd-eval pose` results in docs/realval/.

AUC@10 is the row whose weights_sha256 is the shipped file's (as in the manifest); FPS and the
baselines come from one call that measured every variant side by side (REFERENCE_CALL), so the
speeds are comparable with each other. FPS depends on the architecture, not the weights.

  python docs/realval_plot.py
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs/realval"
REFERENCE_CALL = RESULTS / "pose_2026-12-22_shipped_subpixel.json"
OUT = RESULTS / "auc_vs_fps_shipped.png"


def shipped_rows() -> list[dict]:
    sys.path.insert(0, str(REPO))
    manifest = json.loads((REPO / "clidd_ros/weights/manifest.json").read_text())["variants"]
    reference = json.loads(REFERENCE_CALL.read_text())
    by_sha = {}
    for path in sorted(RESULTS.glob("pose_*.json")):
        for row in json.loads(path.read_text()):
            if row.get("keypoints") == "subpixel" and row.get("matcher") == "mnn":
                by_sha.setdefault(row["weights_sha256"], row)
    fps = {row["method"]: row["fps"] for row in reference}
    rows = [{"method": f"CLIDD-{variant}", "AUC@10": by_sha[entry["sha256"]]["AUC@10"],
             "fps": fps[f"CLIDD-{variant}"]} for variant, entry in manifest.items()]
    return rows + [row for row in reference if not row["method"].startswith("CLIDD")]


def main() -> int:
    sys.path.insert(0, str(REPO))
    from clidd_ros.tools.eval_cli import plot_auc_vs_fps

    rows = shipped_rows()
    plot_auc_vs_fps(rows, OUT, "185 real pose pairs, 2048 keypoints, the shipped files")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
