"""The shipping rule: when a trained file may replace a shipped one, and the manifest record
of what every shipped file is, where it came from and how accurate it is.

A candidate replaces the shipped file of its variant only when, measured in one
``clidd-eval pose`` call beside it on the real pairs:

* the 5th percentile of the paired, scene-stratified bootstrap of its AUC@10 change is above
  zero (:func:`..evaluation.compare.paired_comparison`: the gain is not run-to-run noise);
* its AUC@10 change with any one scene left out is not negative (no single scene carries it);
* its EVD MHA@3 (``clidd-eval homography``) does not fall, when those results are given.

Otherwise nothing on disk changes. Figures are only ever attached to the file whose sha256
the result row names.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from ..evaluation.compare import (
    BOOTSTRAP_DRAWS,
    BOOTSTRAP_SEED,
    PairedComparison,
    auc_interval,
    paired_comparison,
)
from ..evaluation.cycles import row_changes
from ..evaluation.matchers import choose_settings
from ..evaluation.methods import row_keypoints
from ..evaluation.pose import LEAVE_ONE_OUT, row_leave_one_scene_out
from ..model.config import VARIANTS
from ..model.weights import EXTENSION, sha256_of

REAL_POSE_PROTOCOL = ("clidd-eval pose --root ../shared/data/realval/pose: 185 real pairs "
                      "of 6 calibrated scenes, 2048 {keypoints} keypoints, MNN, essential matrix "
                      "USAC_MAGSAC at 1 px / focal, error = max(rotation, translation "
                      "direction), failure = 180 deg, AUC in %; interval: 90 % of a "
                      "bootstrap over the pairs resampled within each scene ({draws} draws, "
                      "seed {seed})")
REAL_HOMOGRAPHY_PROTOCOL = ("clidd-eval homography --root ../shared/data/realval/homography: "
                            "14 extreme-viewpoint planar pairs (EVD), 2048 {keypoints} "
                            "keypoints, MNN, USAC_MAGSAC 3 px, MHA@t = % of pairs with mean "
                            "corner error <= t")
MATCHER_PROTOCOL = ("clidd-eval pose --matchers on ../shared/data/realval/pose: the real-pose "
                    "protocol above with each matcher setting on the same 2048 {keypoints} "
                    "keypoints of the shipped file")
SYNTHETIC_PROTOCOL = ("clidd-eval on ../shared/data/images/val: 62 synthetic homography "
                      "pairs, 640x480, 1024 {keypoints} keypoints, MNN, USAC_MAGSAC, seed 0")
POSE_KEYS = ("AUC@5", "AUC@10", "AUC@20", "median_error_deg", "matches", "inliers", "pairs")
HOMOGRAPHY_KEYS = ("MHA@1", "MHA@3", "MHA@5", "MHA@10", "precision@3", "matches", "inliers",
                   "pairs")
SYNTHETIC_DROPPED = ("method", "keypoints", "corner_errors", "weights_sha256", "matcher")


class ShipError(ValueError):
    """A request the rule cannot judge: a missing file, row or manifest entry."""


def _mode_words(keypoints: str) -> dict[str, str]:
    return {"keypoints": "sub-pixel" if keypoints == "subpixel" else "integer"}


def read_rows(path: Path) -> list[dict]:
    try:
        rows = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ShipError(f"cannot read results {path}: {exc}") from None
    if not isinstance(rows, list):
        raise ShipError(f"{path} is not a clidd-eval results file (a list of rows)")
    return rows


def _clidd_rows(rows: list[dict], variant: str | None, keypoints: str) -> list[dict]:
    """CLIDD rows of ``variant`` (any when None) with MNN, ``keypoints`` positions and a
    weights sha256."""
    return [row for row in rows
            if row_keypoints(row) == keypoints and row.get("matcher", "mnn") == "mnn"
            and row.get("weights_sha256")
            and (variant is None or row["method"].split()[0] == f"CLIDD-{variant}")]


def find_row(rows: list[dict], sha256: str, keypoints: str, what: str, path: Path) -> dict:
    """The row measured on the file with ``sha256``; a clear error when there is none."""
    for row in _clidd_rows(rows, None, keypoints):
        if row["weights_sha256"] == sha256:
            return row
    raise ShipError(f"{path} has no {keypoints} MNN row for {what} (sha256 {sha256[:12]}): "
                    "measure the shipped file and the candidate in one call, e.g. clidd-eval "
                    "pose --variant V --variant V --weights clidd_ros/weights/V.pt "
                    "--weights CANDIDATE")


def pose_record(row: dict, keypoints: str, draws: int = BOOTSTRAP_DRAWS,
                seed: int = BOOTSTRAP_SEED) -> dict:
    """The manifest's real pose metrics of a row: AUCs, per scene, leave-one-scene-out and the
    AUC@10 interval (when the row holds its per-pair errors)."""
    record = {k: row[k] for k in POSE_KEYS if k in row}
    if "scenes" in row:
        record["per_scene_AUC@10"] = {n: s["AUC@10"] for n, s in row["scenes"].items()}
    left_out = row_leave_one_scene_out(row)
    if left_out:
        record[LEAVE_ONE_OUT] = left_out
    if row.get("pairs_detail"):
        record["AUC@10_interval"] = list(auc_interval(row, draws, seed).as_dict()["interval"])
    record["protocol"] = REAL_POSE_PROTOCOL.format(**_mode_words(keypoints), draws=draws,
                                                   seed=seed)
    return record


def homography_record(row: dict, keypoints: str) -> dict:
    return {**{k: row[k] for k in HOMOGRAPHY_KEYS if k in row},
            "protocol": REAL_HOMOGRAPHY_PROTOCOL.format(**_mode_words(keypoints))}


def synthetic_record(rows: list[dict], sha256: str, keypoints: str) -> dict | None:
    """Synthetic validation metrics measured on the file with ``sha256`` (rows name it)."""
    for row in rows:
        if row_keypoints(row) == keypoints and row.get("weights_sha256") == sha256:
            return {k: v for k, v in row.items() if k not in SYNTHETIC_DROPPED}
    return None


def candidates_measured(entry: dict, pose_rows: list[dict], variant: str) -> list[str]:
    """The distinct files of ``variant`` measured on the real pose pairs: those the entry
    already counts and those in ``pose_rows`` (any keypoint mode)."""
    seen = set(entry.get("real_metrics", {}).get("pose", {}).get("candidates_sha256", []))
    seen.update(row["weights_sha256"] for row in pose_rows
                if row.get("weights_sha256") and row["method"].split()[0] == f"CLIDD-{variant}")
    return sorted(seen)


@dataclass(frozen=True)
class ShipRule:
    draws: int = BOOTSTRAP_DRAWS
    seed: int = BOOTSTRAP_SEED
    keypoints: str = "subpixel"


@dataclass
class Verdict:
    """The rule applied to one candidate against the shipped file of its variant."""

    variant: str
    shipped_sha256: str
    candidate_sha256: str
    comparison: PairedComparison
    shipped_auc: float
    candidate_auc: float
    evd_mha3: tuple[float, float] | None  # (shipped, candidate), None when not measured
    # per sequence (change, low, high) of the median rotation cycle error, degrees
    cycles: dict[str, tuple[float, float, float]] | None = None
    candidate_row: dict = field(repr=False, default_factory=dict)  # its pose results row
    pose_rows: list[dict] = field(repr=False, default_factory=list)  # the whole results file
    failures: list[str] = field(default_factory=list)

    @property
    def ships(self) -> bool:
        return not self.failures

    def table(self) -> str:
        c = self.comparison
        lines = [f"{self.variant}: candidate {self.candidate_sha256[:12]} against shipped "
                 f"{self.shipped_sha256[:12]} on {c.pairs} real pairs",
                 f"  AUC@10 {self.shipped_auc:.1f} -> {self.candidate_auc:.1f}: change "
                 f"{c.delta:+.2f}, 90 % interval {c.low:+.2f} .. {c.high:+.2f} "
                 f"(paired bootstrap within scenes, {c.draws} draws, seed {c.seed})",
                 f"  {'scene':<28}{'change':>8}{'left out':>10}"]
        for scene, change in c.per_scene.items():
            lines.append(f"  {scene:<28}{change:>+8.2f}"
                         f"{c.leave_one_scene_out.get(scene, float('nan')):>+10.2f}")
        if self.evd_mha3 is not None:
            lines.append(f"  EVD MHA@3 {self.evd_mha3[0]:.1f} -> {self.evd_mha3[1]:.1f}")
        else:
            lines.append("  EVD MHA@3 not measured (no --real-homography)")
        for name, (change, low, high) in (self.cycles or {}).items():
            lines.append(f"  {name}: median rotation cycle error {change:+.3f} deg "
                         f"(90 % interval {low:+.3f} .. {high:+.3f})")
        lines += [f"  refused: {reason}" for reason in self.failures] or ["  ships: every "
                                                                          "test passed"]
        return "\n".join(lines)

    def record(self) -> dict:
        worst = self.comparison.worst_left_out
        return {"compared_with_sha256": self.shipped_sha256,
                **self.comparison.as_dict(),
                "worst_left_out": worst and {"scene": worst[0], "delta_AUC@10": worst[1]},
                "evd_MHA@3": list(self.evd_mha3) if self.evd_mha3 else None,
                "cycle_median_change_deg": self.cycles and {
                    name: {"change": c[0], "interval": [c[1], c[2]]}
                    for name, c in self.cycles.items()},
                "passed": self.ships, "failures": list(self.failures)}


def load_manifest(weights_dir: Path) -> dict:
    path = weights_dir / "manifest.json"
    return json.loads(path.read_text()) if path.is_file() else {"variants": {}}


def write_manifest(weights_dir: Path, manifest: dict) -> None:
    """Variants in the canonical order, written whole or not at all."""
    manifest["variants"] = {v: manifest["variants"][v] for v in VARIANTS
                            if v in manifest["variants"]}
    path = weights_dir / "manifest.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(path)


def _shipped_sha256(weights_dir: Path, variant: str, manifest: dict) -> str:
    entry = manifest["variants"].get(variant)
    path = weights_dir / f"{variant}{EXTENSION}"
    if entry is None or not path.is_file():
        raise ShipError(f"no shipped {variant} in {weights_dir} to compare with: the rule "
                        "only replaces shipped files")
    actual = sha256_of(path)
    if actual != entry["sha256"]:
        raise ShipError(f"{path} (sha256 {actual[:12]}) is not the file the manifest records "
                        f"({entry['sha256'][:12]}): restore it before shipping")
    return actual


def _cycle_changes(path: Path, shipped_sha: str, candidate_sha: str, variant: str,
                   candidate: Path, rule: ShipRule) -> dict[str, tuple[float, float, float]]:
    rows = read_rows(path)
    before = find_row(rows, shipped_sha, rule.keypoints, f"the shipped {variant}", path)
    after = find_row(rows, candidate_sha, rule.keypoints, str(candidate), path)
    try:
        return row_changes(before, after, rule.draws, rule.seed)
    except ValueError as exc:
        raise ShipError(f"{path}: {exc}") from None


def judge(variant: str, candidate: Path, pose: Path, homography: Path | None,
          weights_dir: Path, rule: ShipRule = ShipRule(), cycles: Path | None = None
          ) -> Verdict:
    """Apply the shipping rule; raises ShipError when it cannot be applied. ``cycles``
    (clidd-eval cycles results) adds a veto from sequences that chose no file: the candidate
    must not be worse there beyond the noise."""
    if not Path(candidate).is_file():
        raise ShipError(f"candidate not found: {candidate}")
    manifest = load_manifest(weights_dir)
    shipped_sha = _shipped_sha256(weights_dir, variant, manifest)
    candidate_sha = sha256_of(Path(candidate))
    if candidate_sha == shipped_sha:
        raise ShipError(f"{candidate} is the shipped {variant} file itself")
    pose_rows = read_rows(pose)
    shipped_row = find_row(pose_rows, shipped_sha, rule.keypoints, f"the shipped {variant}",
                           pose)
    candidate_row = find_row(pose_rows, candidate_sha, rule.keypoints, f"{candidate}", pose)
    try:
        comparison = paired_comparison(shipped_row, candidate_row, rule.draws, rule.seed)
    except ValueError as exc:
        raise ShipError(f"{pose}: {exc}") from None
    evd = None
    if homography is not None:
        rows = read_rows(homography)
        evd = tuple(float(find_row(rows, sha, rule.keypoints, what, homography)["MHA@3"])
                    for sha, what in ((shipped_sha, f"the shipped {variant}"),
                                      (candidate_sha, str(candidate))))
    cycle_changes = None if cycles is None else _cycle_changes(
        cycles, shipped_sha, candidate_sha, variant, candidate, rule)
    verdict = Verdict(variant, shipped_sha, candidate_sha, comparison,
                      float(shipped_row["AUC@10"]), float(candidate_row["AUC@10"]), evd,
                      cycle_changes, candidate_row, pose_rows)
    if comparison.low <= 0:
        verdict.failures.append(
            f"the 5th percentile of the AUC@10 change is {comparison.low:+.2f}, not above 0: "
            "the gain is within the noise of these pairs")
    worst = comparison.worst_left_out
    if worst is not None and worst[1] < 0:
        carried = ": one scene carries the gain" if comparison.delta > 0 else ""
        verdict.failures.append(f"with {worst[0]} left out the AUC@10 change is "
                                f"{worst[1]:+.2f}{carried}")
    if evd is not None and evd[1] < evd[0]:
        verdict.failures.append(f"EVD MHA@3 falls {evd[0]:.1f} -> {evd[1]:.1f}")
    for name, (change, low, _) in (cycle_changes or {}).items():
        if low > 0:
            verdict.failures.append(
                f"on {name} the median rotation cycle error rises {change:+.3f} deg, beyond "
                f"the noise (5th percentile {low:+.3f})")
    return verdict


def training_data(summary: dict) -> dict:
    """Where a run's training crops came from: the cache records kept with the run, else
    those of the cache files its config names (when they are still there)."""
    if summary.get("data"):
        return {"caches": summary["data"]}
    from .teacher import cache_provenance

    files = [f for f in str(summary.get("config", {}).get("cache", "")).split(",") if f]
    if files and all(Path(f).is_file() for f in files):
        return {"caches": [cache_provenance(f) for f in files],
                "note": "read from the cache files named in the run's config when shipping"}
    return {"note": "not recorded: the run predates provenance records and its cache "
                    "files are gone", "caches": files}


def _origin(init: dict, previous: dict) -> dict:
    """What a fine-tuned file started from, with what those weights had cost when they are
    the entry it replaces."""
    if previous.get("sha256") == init["sha256"]:
        return {"sha256": init["sha256"], **{k: previous[k] for k in (
            "iterations", "wall_time_s", "fine_tuned_from") if k in previous}}
    return {"sha256": init["sha256"], "path": init["path"]}


def run_summary(candidate: Path) -> dict:
    """The training run's summary.json beside the candidate: its provenance."""
    path = Path(candidate).parent / "summary.json"
    if not path.is_file():
        raise ShipError(f"no {path}: ship the VARIANT.pt of a clidd-train run folder, which "
                        "holds the run's provenance")
    return json.loads(path.read_text())


def ship(verdict: Verdict, candidate: Path, weights_dir: Path,
         homography: Path | None = None, synthetic: list[Path] = (),
         forced_reason: str | None = None, rule: ShipRule = ShipRule()) -> dict:
    """Copy the candidate over the shipped file and write its manifest entry. A verdict that
    did not pass ships only with ``forced_reason``, which the entry records."""
    if not verdict.ships and not forced_reason:
        raise ShipError(f"{verdict.variant}: the rule refused the candidate; ship it anyway "
                        "only with --force --reason TEXT")
    summary = run_summary(candidate)
    manifest = load_manifest(weights_dir)
    previous = manifest["variants"].get(verdict.variant, {})
    target = weights_dir / f"{verdict.variant}{EXTENSION}"
    entry = {
        "file": target.name,
        "sha256": verdict.candidate_sha256,
        "storage": "float16 state dict (official key layout), loaded as float32",
        "iterations": summary["iterations"],
        "wall_time_s": summary["wall_time_s"],
        "machine": summary["machine"],
        "final_losses": summary["final_losses"],
        "training_config": summary["config"],
        "training_data": training_data(summary),
    }
    if "init" in summary:
        entry["fine_tuned_from"] = _origin(summary["init"], previous)
    if "weights" in summary:  # a run with a weight average exports two files
        averaged = Path(candidate).name == summary["weights"]["averaged"]
        entry["weight_average"] = {"decay": summary["weights"]["decay"],
                                   "file_shipped": "average" if averaged else "last step"}
    entry["real_metrics"] = {"pose": {
        **pose_record(verdict.candidate_row, rule.keypoints, rule.draws, rule.seed),
        "candidates_sha256": candidates_measured(previous, verdict.pose_rows,
                                                 verdict.variant)}}
    entry["real_metrics"]["pose"]["candidates_measured"] = len(
        entry["real_metrics"]["pose"]["candidates_sha256"])
    if homography is not None:
        entry["real_metrics"]["homography"] = homography_record(
            find_row(read_rows(homography), verdict.candidate_sha256, rule.keypoints,
                     str(candidate), homography), rule.keypoints)
    for path in synthetic:
        metrics = synthetic_record(read_rows(path), verdict.candidate_sha256, rule.keypoints)
        if metrics is not None:
            entry["metrics"] = metrics
            entry["metrics_protocol"] = SYNTHETIC_PROTOCOL.format(**_mode_words(rule.keypoints))
    entry["selection"] = {**verdict.record(), "forced_reason": forced_reason}
    for other in manifest["variants"].values():  # paired figures of the replaced file
        other.get("real_metrics", {}).get("pose", {}).get("versus", {}).pop(verdict.variant,
                                                                             None)
    shutil.copyfile(candidate, target)
    manifest["variants"][verdict.variant] = entry
    write_manifest(weights_dir, manifest)
    return entry


def record_shipped(weights_dir: Path, variants: list[str], pose: list[Path] = (),
                   homography: list[Path] = (), synthetic: list[Path] = (),
                   rule: ShipRule = ShipRule(), matchers: list[Path] = ()) -> list[str]:
    """Record the metrics measured on the shipped files themselves (rows naming their
    sha256), count every file of each variant the pose results measured, and record the
    matcher settings chosen from ``clidd-eval pose --matchers`` results; returns what was
    recorded, one line per variant."""
    manifest = load_manifest(weights_dir)
    pose_rows = [row for path in pose for row in read_rows(path)]
    shipped_rows = {}
    homography_rows = [row for path in homography for row in read_rows(path)]
    synthetic_rows = [row for path in synthetic for row in read_rows(path)]
    matcher_choices = _matcher_choices(manifest, matchers, rule)
    done = []
    for variant in variants:
        entry = manifest["variants"].get(variant)
        if entry is None:
            continue
        sha, what = entry["sha256"], []
        real = entry.setdefault("real_metrics", {})
        rows = [r for r in _clidd_rows(pose_rows, variant, rule.keypoints)
                if r["weights_sha256"] == sha]
        counted = candidates_measured(entry, pose_rows, variant)
        if rows:
            # the same file: its paired figures against the others (by sha256) still hold
            versus = real.get("pose", {}).get("versus")
            real["pose"] = pose_record(rows[-1], rule.keypoints, rule.draws, rule.seed)
            if versus:
                real["pose"]["versus"] = versus
            shipped_rows[variant] = rows[-1]
            what.append("pose")
        if "pose" in real and counted:
            real["pose"]["candidates_sha256"] = counted
            real["pose"]["candidates_measured"] = len(counted)
        rows = [r for r in _clidd_rows(homography_rows, variant, rule.keypoints)
                if r["weights_sha256"] == sha]
        if rows:
            real["homography"] = homography_record(rows[-1], rule.keypoints)
            what.append("homography")
        metrics = synthetic_record(synthetic_rows, sha, rule.keypoints)
        if metrics is not None:
            entry["metrics"] = metrics
            entry["metrics_protocol"] = SYNTHETIC_PROTOCOL.format(**_mode_words(rule.keypoints))
            what.append("synthetic")
        if variant in matcher_choices:
            entry["matcher"] = matcher_choices[variant]
            what.append(f"matcher ({matcher_choices[variant]['spec']})")
        if what:
            done.append(f"{variant}: recorded {', '.join(what)} metrics of {sha[:12]}")
    for variant, versus in versus_records(shipped_rows, rule).items():
        # merged: recording some variants keeps their figures against the others
        manifest["variants"][variant]["real_metrics"]["pose"].setdefault("versus", {}).update(
            versus)
    write_manifest(weights_dir, manifest)
    return done


def _matcher_choices(manifest: dict, matchers: list[Path], rule: ShipRule) -> dict[str, dict]:
    """{variant: matcher record} from the setting rows measured on each shipped file."""
    shipped = {v: e["sha256"] for v, e in manifest["variants"].items()}
    rows, sources = [], {}
    for path in matchers:
        for row in read_rows(path):
            if (row.get("match_settings") and row_keypoints(row) == rule.keypoints
                    and shipped.get(row.get("variant")) == row.get("weights_sha256")):
                rows.append(row)
                sources[row["variant"]] = Path(path).name
    choices = choose_settings(rows, rule.draws, rule.seed)
    for variant, choice in choices.items():
        choice["results"] = sources[variant]
        choice["protocol"] = MATCHER_PROTOCOL.format(**_mode_words(rule.keypoints))
    return choices


def versus_records(rows: dict[str, dict], rule: ShipRule = ShipRule()) -> dict[str, dict]:
    """{V: {W: paired AUC@10 change of V's file over W's}} for every two variants whose
    shipped files have rows with per-pair errors; what ``variant: auto`` weighs a slower
    variant by (variant_select.choose)."""
    rows = {v: row for v, row in rows.items() if row.get("pairs_detail")}
    records = {}
    for variant, row in rows.items():
        records[variant] = {}
        for other, other_row in rows.items():
            if other != variant:
                c = paired_comparison(other_row, row, rule.draws, rule.seed)
                records[variant][other] = {"sha256": other_row["weights_sha256"],
                                           "delta": c.delta, "interval": [c.low, c.high]}
    return records


def training_budget(entry: dict) -> tuple[int, float, bool]:
    """(iterations, seconds, complete) over the file's run and every run it was fine-tuned
    from; ``complete`` is False when one of them did not record its budget."""
    iterations, seconds, complete = 0, 0.0, True
    while entry:
        if "iterations" in entry:
            iterations += int(entry["iterations"])
            seconds += float(entry.get("wall_time_s", 0.0))
        else:
            complete = False
        entry = entry.get("fine_tuned_from")
    return iterations, seconds, complete


def shipped_table(manifest: dict) -> str:
    """Markdown: each shipped file's real pose AUC@10 with its interval, how many files of
    its variant were measured on these pairs, and its EVD MHA@3 (from the manifest)."""
    lines = ["| variant | AUC@10 | 90 % interval | files measured on these pairs | EVD MHA@3 "
             "| training iterations | training hours |",
             "|---|---:|---|---:|---:|---:|---:|"]
    for variant, entry in manifest["variants"].items():
        pose = entry.get("real_metrics", {}).get("pose", {})
        if "AUC@10" not in pose:
            continue
        low, high = pose.get("AUC@10_interval", (float("nan"), float("nan")))
        evd = entry["real_metrics"].get("homography", {}).get("MHA@3")
        iterations, seconds, complete = training_budget(entry)
        more = "" if complete else "+"  # a run in the chain did not record its budget
        lines.append(f"| {variant} | {pose['AUC@10']:.1f} | {low:.1f} – {high:.1f} | "
                     f"{pose.get('candidates_measured', 1)} | "
                     f"{'' if evd is None else f'{evd:.1f}'} | {iterations}{more} | "
                     f"{seconds / 3600:.1f}{more} |")
    return "\n".join(lines) + "\n"
