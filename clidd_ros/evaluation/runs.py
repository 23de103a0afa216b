"""The runs of `clidd-eval` (pose, real and synthetic homographies): the methods a command line
asks for, a table row per method on stdout as each one ends, and results.json / .csv / .md
(and the AUC-against-FPS plot) in the output folder. ``args`` is the parsed command line of
:mod:`clidd_ros.tools.eval_cli`."""
from __future__ import annotations

import csv
import json
import sys
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

from ..model.config import VARIANTS
from .matchers import DEFAULT_SPECS, parse_spec, spec_of
from .methods import row_keypoints
from .pose import (
    AUC_THRESHOLDS,
    LEAVE_ONE_OUT,
    evaluate_matchers,
    evaluate_scenes,
    leave_one_scene_out,
    load_scenes,
    row_leave_one_scene_out,
    summarise,
)

BASELINES = ("ORB", "SIFT", "aliked-t16", "aliked-n16", "aliked-n32")
KEYPOINT_MODES = ("subpixel", "integer", "both")


def methods_from_args(args) -> list:
    from .methods import aliked_method, clidd_method, opencv_method

    variants = args.variant or []
    if variants == ["all"]:
        variants = list(VARIANTS)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}; choose among "
                         f"{', '.join(VARIANTS)} or 'all'")
    weights = args.weights or [None] * len(variants)
    if len(weights) != len(variants):
        raise ValueError("give one --weights per --variant (or none)")
    methods = []
    size = {"max_image_size": args.max_image_size} if args.max_image_size else {}
    modes = [True, False] if args.keypoints == "both" else [args.keypoints == "subpixel"]
    for variant, path in zip(variants, weights):
        for subpixel in modes:
            methods.append(clidd_method(variant, path, args.max_keypoints, subpixel=subpixel,
                                        **size))
    for name in filter(None, (b.strip() for b in args.baselines.split(","))):
        if name.upper() in ("ORB", "SIFT"):
            methods.append(opencv_method(name.upper(), args.max_keypoints))
        elif name.lower() in BASELINES:
            methods.append(aliked_method(name.lower(), args.max_keypoints))
        else:
            raise ValueError(f"unknown baseline {name!r}; choose among {', '.join(BASELINES)}")
    if not methods:
        raise ValueError("nothing to evaluate: give --variant and/or --baselines")
    for method in methods:
        method.matcher = args.matcher
    return methods


def _set_threads(threads: int | None) -> None:
    if threads:
        import cv2
        import torch

        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)


def markdown_table(results: list[dict], columns: list[str], scenes: bool = False) -> str:
    """The rows as a markdown table of ``columns`` (and AUC@10 per scene)."""
    names = list(results[0]["scenes"]) if scenes else []
    header = ["method", *columns, *(f"{n} AUC@10" for n in names)]
    lines = ["| " + " | ".join(header) + " |",
             "|---|" + "---:|" * (len(header) - 1)]
    for row in results:
        cells = [row["method"], *(f"{row[c]:.1f}" for c in columns),
                 *(f"{row['scenes'][n]['AUC@10']:.1f}" for n in names)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_results(out: Path | None, results: list[dict], table: str | None = None) -> None:
    """results.json (everything), results.csv (the scalar columns) and, when given, the
    markdown ``table`` as results.md in ``out``."""
    if out is None or not results:
        return
    out.mkdir(parents=True, exist_ok=True)
    if table is not None:
        (out / "results.md").write_text(table)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    columns = [k for k, v in results[0].items() if not isinstance(v, (dict, list))]
    with open(out / "results.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results)


def run_homography(args) -> int:
    from .homography import evaluate_pairs, synthetic_pairs

    _set_threads(args.threads)
    pairs = synthetic_pairs(args.images, seed=args.seed)[: args.limit]
    methods = methods_from_args(args)
    results = []
    print(f"{len(pairs)} synthetic pairs from {args.images} (seed {args.seed}), "
          f"{args.max_keypoints} keypoints, {args.matcher} + USAC_MAGSAC")
    print(f"{'method':<28}{'MHA@1':>7}{'MHA@3':>7}{'MHA@5':>7}{'prec@3':>8}{'match':>7}"
          f"{'inl':>6}{'s/img':>8}")
    for method in methods:
        row = {"method": method.name, "weights_sha256": method.weights_sha256,
               "keypoints": method.keypoints, **evaluate_pairs(method, pairs)}
        results.append(row)
        print(f"{row['method']:<28}{row['MHA@1']:>7.1f}{row['MHA@3']:>7.1f}{row['MHA@5']:>7.1f}"
              f"{row['precision@3']:>8.1f}{row['matches']:>7.0f}{row['inliers']:>6.0f}"
              f"{row['seconds_per_image']:>8.3f}", flush=True)
    write_results(args.out, results)
    return 0


def run_real_homography(args) -> int:
    from .homography import evaluate_pairs, real_pairs

    _set_threads(args.threads)
    pairs = real_pairs(args.root)
    methods = methods_from_args(args)
    thresholds = (1, 3, 5, 10)
    print(f"{len(pairs)} real homography pairs from {args.root}, {args.max_keypoints} "
          f"keypoints, {args.matcher} + USAC_MAGSAC (3 px); MHA@t = % of pairs with mean "
          "corner error <= t px")
    print(f"{'method':<28}" + "".join(f"{f'MHA@{t}':>8}" for t in thresholds)
          + f"{'prec@3':>8}{'match':>7}{'inl':>6}{'s/img':>8}")
    results = []
    for method in methods:
        row = {"method": method.name, "matcher": method.matcher,
               "weights_sha256": method.weights_sha256, "keypoints": method.keypoints,
               **evaluate_pairs(method, pairs, thresholds)}
        results.append(row)
        print(f"{row['method']:<28}" + "".join(f"{row[f'MHA@{t}']:>8.1f}" for t in thresholds)
              + f"{row['precision@3']:>8.1f}{row['matches']:>7.0f}{row['inliers']:>6.0f}"
              f"{row['seconds_per_image']:>8.3f}", flush=True)
    write_results(args.out, results, markdown_table(
        results, [f"MHA@{t}" for t in thresholds] + ["precision@3", "matches", "inliers"]))
    return 0


def sequence_folders(root: Path) -> list[Path]:
    """``root`` if it is a sequence (intrinsics.yaml beside the images), else its
    subfolders that are."""
    root = Path(root)
    if (root / "intrinsics.yaml").is_file():
        return [root]
    folders = sorted(p for p in root.iterdir() if (p / "intrinsics.yaml").is_file()) \
        if root.is_dir() else []
    if not folders:
        raise FileNotFoundError(f"{root}: no image sequence (a folder of images with "
                                "intrinsics.yaml, or a folder of such folders)")
    return folders


def run_cycles(args) -> int:
    from ..bagio import BagError
    from ..vo import CameraModel
    from .cycles import THRESHOLDS_DEG, row_changes, sequence_cycles, summarise
    from .vo import read_sequence

    _set_threads(args.threads)
    try:
        sequences = [read_sequence(folder) for folder in sequence_folders(args.root)]
    except BagError as exc:
        raise ValueError(str(exc)) from exc
    methods = methods_from_args(args)
    within = [f"within_{t:g}_deg" for t in THRESHOLDS_DEG]
    print(f"{len(sequences)} sequence(s) from {args.root}, {args.max_keypoints} keypoints, "
          f"{args.matcher}; rotation cycle error of frame triplets spanning <= {args.max_span} "
          "frames (degrees; no ground truth)")
    results = []
    for method in methods:
        row = {"method": method.name, "matcher": method.matcher,
               "weights_sha256": method.weights_sha256, "keypoints": method.keypoints,
               "max_span": args.max_span, "sequences": {}}
        for frames in sequences:
            row["sequences"][frames.name] = summarise(sequence_cycles(
                method.detect, method.match, frames.name, frames.images,
                CameraModel.from_camera_info(frames.camera_info), args.max_span,
                args.threshold_px))
        # against the first method, on the same triplets
        changes = row_changes(results[0], row) if results else {}
        for name, summary in row["sequences"].items():
            low, high = summary["median_interval_deg"]
            line = (f"{method.name:<28} {name:<16} median {summary['median_deg']:.3f} "
                    f"({low:.3f} .. {high:.3f})  p90 {summary['p90_deg']:.3f}  "
                    + "  ".join(f"{key} {summary[key]:.1f} %" for key in within)
                    + f"  failed pairs {summary['failed_pairs']}/{summary['pairs']}")
            if name in changes:
                change = changes[name]
                summary["median_change_vs_first_deg"] = list(change)
                line += (f"  vs {results[0]['method']}: {change[0]:+.3f} "
                         f"({change[1]:+.3f} .. {change[2]:+.3f})")
            print(line, flush=True)
        results.append(row)
    write_results(args.out, results, cycles_table(results))
    return 0


def cycles_table(results: list[dict]) -> str:
    """Median cycle error (90 % interval) and the share within 0.5 degrees per sequence."""
    names = list(results[0]["sequences"]) if results else []
    header = ["method", *(f"{n} median (90 % interval)" for n in names),
              *(f"{n} within 0.5 deg" for n in names)]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for row in results:
        seqs = row["sequences"]
        cells = [row["method"],
                 *(f"{seqs[n]['median_deg']:.3f} ({seqs[n]['median_interval_deg'][0]:.3f} – "
                   f"{seqs[n]['median_interval_deg'][1]:.3f})" for n in names),
                 *(f"{seqs[n]['within_0.5_deg']:.1f} %" for n in names)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def gains_against_first(results: list[dict]) -> list[str]:
    """For each CLIDD row after the first of its variant (same keypoints and matcher): its
    AUC@10 change against that row overall, and the smallest change with one scene left out
    (a gain that one scene makes alone is no gain there)."""
    lines, first = [], {}  # first: {(variant, keypoints, matcher): (row, its left-out AUCs)}
    for row in results:
        left_out = row_leave_one_scene_out(row) if row["method"].startswith("CLIDD-") else {}
        if not left_out:
            continue
        key = (row["method"].split()[0], row_keypoints(row), row.get("matcher"))
        base, base_left_out = first.setdefault(key, (row, left_out))
        if base is row:
            continue
        change = {scene: left_out[scene] - base_left_out[scene] for scene in left_out}
        worst = min(change, key=change.get)
        lines.append(f"{row['method']} against {base['method']}: AUC@10 "
                     f"{row['AUC@10'] - base['AUC@10']:+.1f}; with one scene left out "
                     f"{change[worst]:+.1f} at worst (without {worst})")
    return lines


def _pose_row(method, pair_results, seconds: float, names: list[str]) -> dict:
    """One method's results.json row: the overall figures, per scene, per pair."""
    summary = summarise(pair_results)
    return {"method": method.name, "matcher": method.matcher,
            "weights_sha256": method.weights_sha256, "keypoints": method.keypoints,
            **summary["all"],
            "fps": 1.0 / seconds if seconds else 0.0, "seconds_per_image": seconds,
            "scenes": {n: summary[n] for n in names},
            LEAVE_ONE_OUT: leave_one_scene_out(pair_results),
            "pairs_detail": [{"scene": r.scene, "pair": list(r.pair),
                              "error_deg": r.error_deg, "matches": r.matches,
                              "inliers": r.inliers} for r in pair_results]}


def matcher_settings(text: str | None) -> dict:
    """{spec: MatchSettings} of --matchers (each spec as spec_of writes it back)."""
    if not text:
        return {}
    specs = DEFAULT_SPECS if text.strip() == "grid" else [t for t in text.split(",") if t.strip()]
    settings = {}
    for spec in specs:
        parsed = parse_spec(spec)
        settings[spec_of(parsed)] = parsed
    return settings


def _matcher_rows(method, settings: dict, scenes, threshold_px: float, on_pair,
                  names: list[str]) -> list[dict]:
    """One row per matcher setting of one CLIDD method, each image detected once."""
    matchers = {spec: (lambda d0, d1, s=s: s.match(d0, d1)[:2]) for spec, s in settings.items()}
    by_spec, seconds = evaluate_matchers(method.detect, matchers, scenes, threshold_px, on_pair)
    rows = []
    for spec, pair_results in by_spec.items():
        row = _pose_row(method, pair_results, seconds, names)
        row.update(method=f"{method.name} [{spec}]", matcher=spec,
                   match_settings=asdict(settings[spec]), variant=method.variant)
        rows.append(row)
    return rows


def run_pose(args) -> int:
    _set_threads(args.threads)
    scenes = load_scenes(args.root)
    methods = methods_from_args(args)
    pairs = sum(len(s.pairs) for s in scenes)
    print(f"{pairs} pose pairs in {len(scenes)} scenes under {args.root}, {args.max_keypoints} "
          f"keypoints, {args.matcher}, essential matrix USAC_MAGSAC "
          f"({args.threshold_px} px / focal), error = max(rotation, translation direction), "
          "failure = 180 deg")
    names = [s.name for s in scenes]
    settings = matcher_settings(args.matchers)
    print(f"{'method':<28}" + "".join(f"{f'AUC@{t}':>8}" for t in AUC_THRESHOLDS)
          + f"{'match':>7}{'inl':>6}{'FPS':>7}  AUC@10 per scene: " + " ".join(names),
          flush=True)
    results = []
    # The rows go to stdout as each method ends; the bar (stderr) shows the pairs meanwhile.
    with tqdm(total=pairs * len(methods), unit="pair", desc="pose", file=sys.stderr,
              disable=args.no_progress) as bar:
        for method in methods:
            bar.set_postfix_str(method.name, refresh=False)
            if settings and method.variant:
                rows = _matcher_rows(method, settings, scenes, args.threshold_px, bar.update,
                                     names)
            else:
                pair_results, seconds = evaluate_scenes(method, scenes, args.threshold_px,
                                                        on_pair=bar.update)
                rows = [_pose_row(method, pair_results, seconds, names)]
            for row in rows:
                results.append(row)
                bar.write(f"{row['method']:<28}"
                          + "".join(f"{row[f'AUC@{t}']:>8.1f}" for t in AUC_THRESHOLDS)
                          + f"{row['matches']:>7.0f}{row['inliers']:>6.0f}{row['fps']:>7.1f}  "
                          + " ".join(f"{row['scenes'][n]['AUC@10']:.1f}" for n in names),
                          file=sys.stdout)
            sys.stdout.flush()
    gains = gains_against_first(results)
    for line in gains:
        print(line)
    write_results(args.out, results, markdown_table(
        results, [f"AUC@{t}" for t in AUC_THRESHOLDS] + ["matches", "inliers", "fps"],
        scenes=True) + "".join(f"\n{line}\n" for line in gains))
    if args.plot and args.out:
        plot_auc_vs_fps(results, args.out / "auc_vs_fps.png",
                        f"{pairs} real pose pairs, {args.max_keypoints} keypoints")
    return 0


def plot_auc_vs_fps(results: list[dict], path: Path, subtitle: str) -> None:
    """AUC@10 against extraction FPS, one labelled point per method (log FPS axis); each
    label takes the first of a few offsets where it overlaps no other label or point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for row in results:
        clidd = row["method"].startswith("CLIDD")
        ax.scatter(row["fps"], row["AUC@10"], marker="o" if clidd else "s",
                   color="tab:red" if clidd else "tab:gray", zorder=3)
    ax.set_xscale("log")
    ax.set_xlabel("extraction FPS on this machine (log)")
    ax.set_ylabel("relative pose AUC@10 (%)")
    ax.set_title(f"Accuracy vs speed: {subtitle}", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.margins(x=0.12, y=0.08)
    fig.tight_layout()
    renderer = fig.canvas.get_renderer()
    taken = [ax.transData.transform((row["fps"], row["AUC@10"])) for row in results]
    taken = [matplotlib.transforms.Bbox([xy - 4, xy + 4]) for xy in taken]
    offsets = [(5, 3), (5, -11), (-5, 3), (-5, -11), (5, 12), (5, -20), (-5, 12), (-5, -20)]
    for row in sorted(results, key=lambda r: r["AUC@10"], reverse=True):
        for dx, dy in offsets:
            label = ax.annotate(row["method"].replace("CLIDD-", ""), (row["fps"], row["AUC@10"]),
                                textcoords="offset points", xytext=(dx, dy), fontsize=8,
                                ha="left" if dx > 0 else "right")
            box = label.get_window_extent(renderer)
            if not any(box.overlaps(other) for other in taken):
                break
            label.remove()
        else:  # every place is taken: the first one, with a line to its point
            label = ax.annotate(row["method"].replace("CLIDD-", ""),
                                (row["fps"], row["AUC@10"]), textcoords="offset points",
                                xytext=(14, -26), fontsize=8,
                                arrowprops={"arrowstyle": "-", "lw": 0.5})
            box = label.get_window_extent(renderer)
        taken.append(box)
    fig.savefig(path, dpi=110)
    plt.close(fig)
