"""`clidd-bench match`: match() beside extraction on the same machine and thread count, and
the matcher node's latency over a replayed bag.

Phase 1, in turn (:func:`clidd_ros.timing.time_in_turn`: one call of every subject per round,
the order reversed every other round, so a change of load from other jobs hits all alike):
``match()`` for both methods at every ``--n`` keypoints per image (N0 = N1 = N) and ``--dim``
descriptor width, on unit descriptors where image 1's are a noisy permutation of image 0's
(so both matchers find matches), and beside them the extraction references: A48 on 640x480
at 1024 keypoints and M64 on 1024x768 at 4096 keypoints (validation photos, or a synthetic
texture without ../shared). torch uses ``--threads`` threads (default 1) for all of them.
Figures are medians over ``--rounds`` rounds; the bars are ratios of those medians.

Phase 2 (``--node-frames`` > 0): the matcher node process (``clidd-matcher``, its default
parameters) fed over DDS the A48 features (``--node-keypoints``) of the frames of ``--bag``'s
mono topic, extracted once beforehand and published in order at ``--node-rate`` Hz, the bag
replayed ``--node-passes`` times; latency = matches received - features published (one clock,
the probe's), p50 / p99, beside the node's own latency from its /diagnostics.

Writes match.csv and match.md into --out (default bench_output/match).
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from ..matching import METHODS, match
from ..report import command_line, machine_lines, markdown_table, write_csv
from ..timing import percentile, time_in_turn
from .measure import bullets

DEFAULT_OUT = Path("bench_output/match")
DEFAULT_BAG = Path(__file__).resolve().parents[2] / "bags" / "textured_room"
FIELDS = ("subject", "method", "n", "dim", "p50_ms", "rounds", "matches")  # extract: found
# (name, variant, (height, width), keypoints): the extraction each bar compares with
REFERENCES = (("A48 640x480", "A48", (480, 640), 1024),
              ("M64 1024x768", "M64", (768, 1024), 4096))
# (method, n, dim, reference, largest ratio): the bars of the issue this benchmark answers
BARS = (("dual_softmax", 1024, 48, "A48 640x480", 0.5), ("mnn", 1024, 48, "A48 640x480", 0.25),
        ("dual_softmax", 4096, 64, "M64 1024x768", 2.0))
NODE_STARTUP_S = 90.0
TITLE = "# Matching speed"


def section(out: Path) -> list[str]:
    """The report of the last run into ``out`` as a section of docs/benchmarks.md (empty when
    there is none): `clidd-bench all` includes it, it does not rerun it."""
    path = out / "match.md"
    if not path.is_file():
        return []
    body = path.read_text().splitlines()[1:]
    return ["## Matching speed (`clidd-bench match`, its own run)", *body, ""]


def make_descriptors(count: int, dim: int, noise: float = 0.1, seed: int = 0
                     ) -> tuple[np.ndarray, np.ndarray]:
    gen = torch.Generator().manual_seed(seed)
    d0 = torch.nn.functional.normalize(torch.randn(count, dim, generator=gen), dim=1)
    d1 = d0[torch.randperm(count, generator=gen)] + noise * torch.randn(count, dim,
                                                                         generator=gen)
    return d0.numpy(), torch.nn.functional.normalize(d1, dim=1).numpy()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", nargs="+", type=int, default=[1024, 2048, 4096, 8192],
                        help="keypoints per image (default 1024 2048 4096 8192)")
    parser.add_argument("--dim", type=int, nargs="+", default=[48, 64, 128],
                        help="descriptor widths (default 48 64 128)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--rounds", type=int, default=7, help="timed rounds (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-references", action="store_true",
                        help="skip the extraction references (and the bars)")
    parser.add_argument("--bag", type=Path, default=DEFAULT_BAG,
                        help="bag whose mono frames feed the node phase")
    parser.add_argument("--node-frames", type=int, default=120,
                        help="features messages sent to the matcher node (0 skips phase 2)")
    parser.add_argument("--node-rate", type=float, default=10.0,
                        help="features messages per second into the node")
    parser.add_argument("--node-keypoints", type=int, default=1024)


def _reference_call(variant: str, size: tuple[int, int], keypoints: int):
    from ..model.weights import WeightsError, shipped_state_dict
    from .extract import benchmark_images, clidd_subject

    try:
        shipped_state_dict(variant)
        random_weights = False
    except WeightsError:
        random_weights = True  # the cost of the network does not depend on its values
    images = benchmark_images(None, keypoints, size)
    subject = clidd_subject(variant, "cpu", "torch", keypoints, images.images, random_weights)
    return lambda _index: subject.call()[0], images.source  # keypoints found


def phase_match(args) -> tuple[list[dict], list[str]]:
    calls, keys, notes, found = {}, {}, [], {}
    if not args.no_references:
        for name, variant, size, keypoints in REFERENCES:
            extract, source = _reference_call(variant, size, keypoints)
            calls[name] = (lambda _i, extract=extract, name=name:
                           found.__setitem__(name, extract(_i)))
            keys[name] = {"subject": f"extract {name}", "method": "", "n": keypoints, "dim": ""}
            notes.append(f"{name}: {variant} at {keypoints} keypoints on {source}")
    for dim in args.dim:
        for count in args.n:
            d0, d1 = make_descriptors(count, dim)
            for method in args.methods:
                name = f"{method} {count}x{dim}"
                calls[name] = (lambda _i, d0=d0, d1=d1, method=method, name=name:
                               found.__setitem__(name, len(match(d0, d1, method=method)[0])))
                keys[name] = {"subject": "match", "method": method, "n": count, "dim": dim}
    latencies = time_in_turn(calls, args.rounds)
    rows = [{**keys[name], "p50_ms": round(statistics.median(values), 3),
             "rounds": len(values), "matches": found.get(name, "")}
            for name, values in latencies.items()]
    return rows, notes


def bar_lines(rows: list[dict]) -> list[str]:
    by_key = {(r["method"], r["n"], r["dim"]): r["p50_ms"] for r in rows if r["subject"] == "match"}
    reference = {r["subject"][len("extract "):]: r["p50_ms"] for r in rows
                 if r["subject"].startswith("extract ")}
    lines = []
    for method, count, dim, name, largest in BARS:
        if (method, count, dim) not in by_key or name not in reference:
            continue
        ratio = by_key[(method, count, dim)] / reference[name]
        lines.append(f"{method} at {count} x {count} x {dim}-D: {by_key[(method, count, dim)]:.1f}"
                     f" ms = {ratio:.2f}x {name} extraction ({reference[name]:.1f} ms); bar <= "
                     f"{largest}x: {'met' if ratio <= largest else 'NOT met'}")
    return lines


def _bag_features(bag: Path, keypoints: int) -> list[tuple]:
    """(keypoints, scores, descriptors, header) of every frame of the bag's mono topic."""
    from msg_adapters import image_msg_to_extractor_input

    from ..bagio.reader import open_bag
    from ..bagtools.fixtures import MONO_TOPIC
    from ..extractor import Extractor

    extractor = Extractor("A48", device="cpu", backend="torch", max_keypoints=keypoints)
    frames = []
    with open_bag(bag) as reader:
        for conn, _, raw in reader.messages(reader.connections_for([MONO_TOPIC])):
            msg = reader.deserialize(raw, conn.msgtype)
            features = extractor(image_msg_to_extractor_input(msg))
            frames.append((np.asarray(features.keypoints), np.asarray(features.scores),
                           np.asarray(features.descriptors)))
    if len(frames) < 2:
        raise RuntimeError(f"{bag}: fewer than two frames on {MONO_TOPIC}")
    return frames


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (all its threads), from /proc; NaN off Linux."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _stamp_key(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def phase_node(args) -> dict:
    """Phase 2 (see the module docstring)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from msg_adapters import features_to_pointcloud2

    frames = _bag_features(args.bag, args.node_keypoints)
    log = tempfile.TemporaryFile()
    node = subprocess.Popen([sys.executable, "-m", "clidd_ros.nodes.matcher_node", "--ros-args",
                             "-p", "diagnostics_period:=0.5"], stdout=log,
                            stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        probe = Node("clidd_bench_match_probe", context=context, start_parameter_services=False)
        publisher = probe.create_publisher(PointCloud2, "features", qos_profile_sensor_data)
        arrivals: dict[int, float] = {}
        diagnostics: dict[str, str] = {}

        def on_matches(msg) -> None:
            arrivals[_stamp_key(msg)] = time.perf_counter()

        def on_diagnostics(msg) -> None:
            for status in msg.status:
                if status.name.endswith(": matcher"):
                    diagnostics.update({kv.key: kv.value for kv in status.values})

        probe.create_subscription(PointCloud2, "matches", on_matches, 100)
        probe.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(probe)
        threading.Thread(target=executor.spin, daemon=True).start()

        def message(index: int):
            keypoints, scores, descriptors = frames[index % len(frames)]
            msg = features_to_pointcloud2(keypoints, scores, descriptors, None, "A48")
            msg.header.stamp.sec, msg.header.stamp.nanosec = 1 + index // 10**9, index % 10**9
            return msg

        deadline = time.monotonic() + NODE_STARTUP_S
        index = 0
        while not arrivals:  # until the node process answers: discovery and imports done
            if node.poll() is not None or time.monotonic() > deadline:
                log.seek(0)
                raise RuntimeError("the matcher process " + (
                    f"exited with {node.returncode}" if node.returncode is not None
                    else f"matched nothing in {NODE_STARTUP_S:.0f} s") + ": "
                    + log.read().decode(errors="replace")[-2000:])
            publisher.publish(message(index))
            index += 1
            time.sleep(0.2)
        messages = [message(index + k) for k in range(args.node_frames)]
        sent = {}
        time.sleep(1.0)  # the startup messages' matches are out
        cpu_before = _cpu_seconds(node.pid)
        start = time.perf_counter()
        for k, msg in enumerate(messages):
            delay = start + k / args.node_rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent[_stamp_key(msg)] = time.perf_counter()
            publisher.publish(msg)
        time.sleep(1.5)  # the last matches and a diagnostics report covering them
        cpu_ms = (_cpu_seconds(node.pid) - cpu_before) * 1e3 / len(messages)
        executor.shutdown()
        latency = [(arrivals[key] - at) * 1e3 for key, at in sent.items()
                   if key in arrivals]
        return {"sent": len(sent), "matched": len(latency),
                "p50_ms": percentile(latency, 50), "p99_ms": percentile(latency, 99),
                "own_p50_ms": float(diagnostics.get("latency_p50_ms", "nan")),
                "own_p99_ms": float(diagnostics.get("latency_p99_ms", "nan")),
                "cpu_ms_per_message": cpu_ms,
                "matched_with": diagnostics.get("matched_with", "?"),
                "torch_threads": diagnostics.get("torch_threads", "?"),
                "keypoints": int(np.median([len(f[0]) for f in frames])),
                "bag": args.bag.name}
    finally:
        rclpy.shutdown(context=context)
        node.send_signal(2)
        try:
            node.wait(20)
        except subprocess.TimeoutExpired:
            node.kill()
        log.close()


def report(rows: list[dict], notes: list[str], node: dict | None, args) -> str:
    matching = [r for r in rows if r["subject"] == "match"]
    references = [r for r in rows if r["subject"] != "match"]
    lines = [TITLE, "", *bullets([f"command: `{command_line()}`", *machine_lines()])]
    if hasattr(os, "getloadavg") and os.getloadavg()[0] > (os.cpu_count() or 1):
        lines.append("- the machine was loaded by other work (load above its core count at the "
                     "end): "
                     "every figure is slower than on a quiet machine; ratios are of one run")
    lines += ["",
             f"Medians over {args.rounds} rounds; every subject called once per round, in "
             "turn (the order reversed every other round), so all saw the same load. "
             "Synthetic unit descriptors (image 1 a noisy permutation of image 0).", ""]
    lines += [markdown_table(matching, [("method", "method", ""), ("N0 = N1", "n", "d"),
                                        ("D", "dim", "d"), ("p50 ms", "p50_ms", ".2f"),
                                        ("matches", "matches", "d")]), ""]
    if references:
        lines += ["Extraction references (whole call, image in, features out):", "",
                  markdown_table(references, [("extraction", "subject", ""),
                                              ("keypoints", "n", "d"),
                                              ("found", "matches", "d"),
                                              ("p50 ms", "p50_ms", ".2f")]), "",
                  *[f"- {note}" for note in notes], "", "Bars:", "",
                  *[f"- {line}" for line in bar_lines(rows)], ""]
    if node is not None:
        lines += [f"Matcher node (default parameters: matched with {node['matched_with']}, "
                  f"{node['torch_threads']} torch thread(s)), {node['sent']} A48 features "
                  f"messages ({node['keypoints']} keypoints median) of the {node['bag']} bag at "
                  f"{args.node_rate:g} Hz, each matched with the previous one: features "
                  f"published -> matches received p50 {node['p50_ms']:.1f} ms, p99 "
                  f"{node['p99_ms']:.1f} ms ({node['matched']} matched); the node's own "
                  f"latency (features received -> matches published) p50 "
                  f"{node['own_p50_ms']:.1f} ms, p99 {node['own_p99_ms']:.1f} ms; CPU time of "
                  f"the node process per message (all threads, load-independent): "
                  f"{node['cpu_ms_per_message']:.1f} ms.", ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    out = Path(args.out) if args.out else DEFAULT_OUT
    out.mkdir(parents=True, exist_ok=True)
    rows, notes = phase_match(args)
    for row in rows:
        print(",".join(str(row[f]) for f in FIELDS), flush=True)
    for line in bar_lines(rows):
        print(line)
    node = phase_node(args) if args.node_frames > 0 else None
    if node is not None:
        print(f"matcher node: {node}")
    write_csv(out / "match.csv", rows, FIELDS)
    (out / "match.md").write_text(report(rows, notes, node, args))
    print(f"wrote {out / 'match.csv'} and {out / 'match.md'}")
    return 0
