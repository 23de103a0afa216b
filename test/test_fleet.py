"""`clidd-bag process IN... --out DIR` (issue 17) on a real local Ray instance (2 CPUs): a folder
of generated bags with a truncated one and one of an unsupported image encoding, the failure
list and exit status, --resume, chunked bags, a worker killed mid-run, and --engine ray equal
to --engine local message by message.

Both engines run 1 torch thread per process: torch CPU results can depend on the thread count.
The weights are one seeded random draw saved to a file, the same in every worker process.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from bag_helpers import REPO, TYPESTORE
from rosbags.highlevel import AnyReader

import clidd_ros
from clidd_ros.bagio import BagReader, BagWriter
from clidd_ros.bagio import messages as m
from clidd_ros.bagtools import fixtures
from clidd_ros.fleet import FleetSettings, InputRow, find_inputs, run_fleet
from clidd_ros.fleet import resume as fleet_resume
from clidd_ros.fleet.resume import input_digest
from clidd_ros.fleet.tasks import ProgressBoard, plan_tasks
from clidd_ros.fleet.workers import FleetWorker, RayFleetWorker
from clidd_ros.model import build_model
from clidd_ros.model.config import VARIANTS, get_config
from clidd_ros.model.weights import sha256_of
from clidd_ros.pipeline import ExtractorSettings, MatchSettings
from clidd_ros.tools.bag_cli import main
from msg_adapters import pointcloud2_to_features

ray = pytest.importorskip("ray")

SIZE = ("--width", "96", "--height", "72")
GOOD = ("a", "b", "day2/c")  # output names of the inputs that must come through
TRUNCATED, BAD_ENCODING = "broken/truncated", "odd/encoding"


@pytest.fixture(scope="module")
def ray_instance():
    # one GPU as Ray counts resources (no CUDA behind it): for the GPU worker count
    ray.init(num_cpus=2, num_gpus=1, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "A48_seeded.pt"
    torch.manual_seed(0)
    torch.save(build_model(get_config("A48")).state_dict(), path)
    return path


def fast(weights) -> list[str]:
    return ["--weights", str(weights), "--device", "cpu", "--max-keypoints", "128",
            "--method", "mnn", "--threshold", "0", "--threads", "1", "--no-progress"]


def fast_settings(weights) -> FleetSettings:
    """fast() as FleetSettings, for run_fleet called here."""
    return FleetSettings(
        ExtractorSettings(weights=str(weights), device="cpu", max_keypoints=128),
        MatchSettings(method="mnn", threshold=0.0), threads=1)


def generate(path: Path, frames: int, *size: str) -> Path:
    assert main(["generate", "textured_room", str(path), "--frames", str(frames),
                 *(size or SIZE)]) == 0
    return path


def write_unsupported_encoding(path: Path, frames: int = 3) -> Path:
    image_cls = m.TYPES[fixtures.IMAGE_TYPE]
    with BagWriter(path) as bag:
        conn = bag.add_topic(fixtures.MONO_TOPIC, fixtures.IMAGE_TYPE)
        for k in range(frames):
            t_ns = fixtures.START_NS + k * 100_000_000
            bag.write_message(conn, t_ns, image_cls(
                header=m.header(t_ns, fixtures.FRAME_ID), height=72, width=96, encoding="nv21",
                is_bigendian=0, step=96, data=np.zeros(96 * 108, np.uint8)))
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """fleet/: a/ and b/ (bag folders), day2/c.mcap (a bare MCAP file), broken/truncated/
    (its MCAP cut in half), odd/encoding/ (images in 'nv21')."""
    root = tmp_path_factory.mktemp("fleet")
    generate(root / "a", 5)
    generate(root / "b", 7)
    c = generate(root / "day2" / "c", 4)
    next(c.glob("*.mcap")).rename(root / "day2" / "c.mcap")
    shutil.rmtree(c)
    truncated = generate(root / TRUNCATED, 6)
    mcap = next(truncated.glob("*.mcap"))
    with open(mcap, "r+b") as stream:
        stream.truncate(mcap.stat().st_size // 2)
    write_unsupported_encoding(root / BAD_ENCODING)
    return root


def messages(bag: Path) -> list[tuple[str, str, int, bytes]]:
    """Every message of a bag in its order: (topic, type, log time, serialized bytes)."""
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        return [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]


def summary_of(out: Path) -> dict:
    data = json.loads((out / "summary.json").read_text())
    return {row["name"]: row for row in data["inputs"]} | {"_run": data}


def process(args, capsys) -> tuple[int, str]:
    code = main(["process", *map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


@pytest.fixture(scope="module")
def processed(inputs, weights, ray_instance, tmp_path_factory):
    """The folder through both engines: {engine: (exit status, DIR)}."""
    out = tmp_path_factory.mktemp("processed")
    done = {}
    for engine in ("local", "ray"):
        target = out / engine
        extra = ["--workers", "2"] if engine == "ray" else []
        code = main(["process", str(inputs), "--out", str(target), "--engine", engine, *extra,
                     *fast(weights)])
        done[engine] = (code, target)
    return done


@pytest.mark.parametrize("engine", ["local", "ray"])
def test_a_folder_of_bags_with_faults(processed, inputs, engine):
    code, out = processed[engine]
    assert code == 1  # an input failed; the others were done
    rows = summary_of(out)
    run = rows.pop("_run")
    assert sorted(rows) == sorted([*GOOD, TRUNCATED, BAD_ENCODING])
    assert run["engine"] == engine and run["failed"] == [str(inputs / TRUNCATED)]
    assert run["frames_skipped"] == [str(inputs / BAD_ENCODING)]
    assert rows[TRUNCATED]["state"] == "failed"
    assert "truncated" in rows[TRUNCATED]["error"] or "corrupt" in rows[TRUNCATED]["error"]
    assert str(inputs / TRUNCATED) in rows[TRUNCATED]["error"]
    assert not (out / TRUNCATED).exists()
    assert rows[BAD_ENCODING]["state"] == "frames skipped"
    assert rows[BAD_ENCODING]["skipped_frames"] == 3 and rows[BAD_ENCODING]["frames"] == 0
    for name, frames in zip(GOOD, (5, 7, 4)):
        row = rows[name]
        assert row["state"] == "ok" and row["frames"] == 2 * frames  # mono + compressed
        assert row["keypoints_p50"] > 0 and row["matches_p50"] > 0 and row["worker"]
        counts = {}
        for topic, _, _, _ in messages(out / name):
            counts[topic] = counts.get(topic, 0) + 1
        assert counts[f"{fixtures.MONO_TOPIC}/features"] == frames
        assert counts[f"{fixtures.MONO_TOPIC}/matches"] == frames - 1
    assert not [p for p in out.rglob(".*partial-*")]


def test_ray_outputs_equal_local_message_by_message(processed):
    (_, local), (_, on_ray) = processed["local"], processed["ray"]
    workers = {summary_of(on_ray)[name]["worker"] for name in GOOD}
    assert all(w.startswith(("w0@", "w1@")) for w in workers)
    for name in [*GOOD, BAD_ENCODING]:
        assert messages(on_ray / name) == messages(local / name), name


def test_summary_table_lists_every_input_and_the_failures(inputs, weights, tmp_path, capsys):
    code, text = process([inputs / "a", inputs / TRUNCATED, "--out", tmp_path / "out",
                          "--engine", "local", *fast(weights)], capsys)
    assert code == 1
    assert "| input | state | frames | keypoints p50 | matches p50 | seconds | worker |" in text
    assert f"failed: {inputs / TRUNCATED}: " in text
    assert "| a | ok | 10 |" in text


def test_resume_skips_complete_outputs_of_unchanged_inputs(inputs, weights, tmp_path, capsys,
                                                           ray_instance):
    folder = tmp_path / "in"
    shutil.copytree(inputs, folder)
    out = tmp_path / "out"
    args = [folder, "--out", out, "--engine", "ray", "--workers", "2", *fast(weights)]
    assert process(args, capsys)[0] == 1
    before = {name: messages(out / name) for name in GOOD}
    code, text = process(args, capsys)
    assert code == 2 and "exist already" in text and "--resume" in text
    shutil.rmtree(folder / "b")
    generate(folder / "b", 6)  # a changed input
    os.utime(out / "a" / "metadata.yaml")  # touched, not changed: still trusted
    code, _ = process([*args, "--resume"], capsys)
    assert code == 1  # the truncated bag fails again
    rows = summary_of(out)
    assert rows["a"]["state"] == rows["day2/c"]["state"] == "up to date"
    assert rows["b"]["state"] == "ok" and rows["b"]["frames"] == 12
    assert messages(out / "a") == before["a"]
    code, _ = process([*args, "--resume", "--max-keypoints", "64"], capsys)  # new settings
    assert all(summary_of(out)[name]["state"] == "ok" for name in GOOD)


def test_chunked_bags_equal_unchunked(inputs, weights, tmp_path, capsys, ray_instance):
    long_bag = generate(tmp_path / "long", 16)
    whole = tmp_path / "whole"
    assert process([long_bag, "--out", whole, "--engine", "local", *fast(weights)],
                   capsys)[0] == 0
    expected = messages(whole / "long")
    for engine, workers in (("ray", ["--workers", "2"]), ("local", [])):
        out = tmp_path / f"chunked_{engine}"
        # 32 image frames (mono + compressed per stamp) in ranges of 5: boundaries fall
        # between the two topics of one stamp as well as between stamps
        code, _ = process([long_bag, "--out", out, "--engine", engine, *workers,
                           "--chunk-frames", "5", *fast(weights)], capsys)
        assert code == 0
        got = messages(out / "long")
        assert len(got) == len(expected) and got == expected, engine
        row = summary_of(out)["long"]
        assert row["frames"] == 32 and row["state"] == "ok"
        if engine == "ray":
            assert len(row["worker"].split(",")) == 2  # both workers took chunks


class GatedWorker(RayFleetWorker):
    """A worker that holds still after its tenth message until the file ``gate`` exists: the
    test kills one mid-bag however fast or loaded the machine is (two 30-frame bags do not
    overlap by themselves when one worker starts late)."""

    gate = ""

    def __init__(self, settings, name, stop=lambda: False):
        super().__init__(settings, name, stop)
        polls = 0

        def gated_stop() -> bool:  # polled between messages
            nonlocal polls
            polls += 1
            while polls > 10 and not os.path.exists(self.gate):
                time.sleep(0.02)
            return stop()

        self.stop = gated_stop


def test_a_killed_worker_is_restarted_and_the_run_completes(weights, tmp_path, ray_instance):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers lack test/
    GatedWorker.gate = str(tmp_path / "gate")
    folder = tmp_path / "in"
    for name in ("p", "q"):
        generate(folder / name, 30, "--width", "192", "--height", "144")
    jobs, _ = find_inputs([folder], tmp_path / "out")
    settings = FleetSettings(
        ExtractorSettings(weights=str(weights), device="cpu", max_keypoints=128),
        MatchSettings(method="mnn", threshold=0.0), threads=1)
    reference = run_fleet(jobs, tmp_path / "out", settings, "local", progress=False)
    assert [r.state for r in reference.rows] == ["ok", "ok"]
    expected = {job.name: messages(job.output) for job in jobs}
    shutil.rmtree(tmp_path / "out")

    engines = []
    run = {}
    thread = threading.Thread(target=lambda: run.update(summary=run_fleet(
        jobs, tmp_path / "out", settings, "ray", workers=2, progress=False,
        engine_ready=engines.append, ray_worker_class=GatedWorker)))
    thread.start()
    deadline = time.monotonic() + 120
    while not engines and time.monotonic() < deadline:
        time.sleep(0.05)
    engine = engines[0]
    # both bags begun (one per worker, each held mid-bag at the gate)
    while (len(list((tmp_path / "out").glob(".*.partial-*"))) < 2
           and time.monotonic() < deadline):
        time.sleep(0.05)
    os.kill(engine.pids[0], signal.SIGKILL)
    (tmp_path / "gate").touch()  # the other worker and the replacement go on
    thread.join(timeout=180)
    assert not thread.is_alive()
    summary = run["summary"]
    assert [r.state for r in summary.rows] == ["ok", "ok"], [r.error for r in summary.rows]
    # the killed attempt left its partial folder; the retry removed it before writing
    assert sum(r.stale_partials_removed for r in summary.rows) == 1
    for job in jobs:
        assert messages(job.output) == expected[job.name]
    assert not list((tmp_path / "out").glob(".*partial-*"))


@pytest.mark.parametrize("args,needle", [
    (["nowhere", "--out", "o"], "no such bag or folder"),
    (["notes.txt", "--out", "o"], "not a bag"),
    (["empty_folder", "--out", "o"], "no bags below this folder"),
    (["{a}", "--out", "o", "--workers", "0", "--engine", "ray"], "--workers must be >= 1"),
    (["{a}", "--out", "o", "--workers", "2", "--engine", "local"], "--workers needs --engine"),
    (["{a}", "--out", "o", "--chunk-frames", "4", "--vo"], "--vo cannot be chunked"),
    (["{a}", "--out", "o", "--chunk-frames", "0"], "--chunk-frames must be >= 1"),
    (["{a}", "{a}", "--out", "o"], "would both be written to"),
    (["{a}", "o", "x"], "give INPUT_BAG OUTPUT_BAG, or the inputs and --out DIR"),
    (["{a}", "o", "--resume"], "--resume"),
    (["{a}", "--out", "o", "--engine", "ray", "--weights", "random"], "--weights random"),
    (["{a}", "--out", "o", "--resume", "--weights", "random"], "cannot trust outputs of"),
])
def test_bad_arguments_exit_2(inputs, tmp_path, capsys, args, needle, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("not a bag")
    (tmp_path / "empty_folder").mkdir()
    args = [str(inputs / "a") if a == "{a}" else a for a in args]
    code, text = process(args + ["--device", "cpu", "--no-progress"], capsys)
    assert code == 2 and needle in text and "Traceback" not in text
    assert not (tmp_path / "o").exists()


def test_without_ray_the_local_engine_runs_and_ray_is_refused(inputs, weights, tmp_path,
                                                             capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    code, text = process([inputs / "a", inputs / "b", "--out", tmp_path / "out",
                          *fast(weights)], capsys)
    assert code == 0 and summary_of(tmp_path / "out")["_run"]["engine"] == "local"
    code, text = process([inputs / "a", "--out", tmp_path / "out2", "--engine", "ray",
                          *fast(weights)], capsys)
    assert code == 2 and "pip install '.[fleet]'" in text


def test_an_output_over_an_input_is_refused(inputs, weights, tmp_path, capsys):
    bag = shutil.copytree(inputs / "a", tmp_path / "in")
    nested = shutil.copytree(inputs / "a", tmp_path / "x" / "a" / "a")
    before = input_digest(bag), input_digest(nested)
    for args in ([bag, "--out", bag],  # the output in/in inside the input bag
                 [tmp_path, "--out", tmp_path],  # in/ found below tmp_path, written over
                 [bag, "--out", tmp_path],  # DIR/in is the input
                 [nested, "--out", tmp_path / "x"]):  # x/a would replace what holds it
        code, text = process([*args, "--overwrite", "--engine", "local", *fast(weights)],
                             capsys)
        assert code == 2 and "would overwrite or lie inside the input" in text, args
    assert (input_digest(bag), input_digest(nested)) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "x"]


def test_the_chunks_of_an_input_run_together_so_an_interruption_keeps_it(weights, tmp_path):
    """Two inputs of equal length, two chunks each, stopped once two chunks are done: the
    first input is complete, whereas chunks run a0, b0, a1, b1 would have finished none."""
    for name in ("a", "b"):
        generate(tmp_path / "in" / name, 8)  # 16 image frames: mono + compressed
    jobs, _ = find_inputs([tmp_path / "in"], tmp_path / "out")
    engines = []
    summary = run_fleet(jobs, tmp_path / "out", fast_settings(weights), "local",
                        chunk_frames=8, progress=False, engine_ready=engines.append,
                        stop=lambda: bool(engines) and engines[0].board.total() >= 16)
    rows = {row.name: row for row in summary.rows}
    assert summary.interrupted
    assert rows["a"].state == "ok" and rows["a"].frames == 16
    assert rows["b"].state == "interrupted" and not (tmp_path / "out" / "b").exists()


def test_an_os_error_fails_its_input_alone_on_the_local_engine(inputs, weights, tmp_path):
    """A real OSError in the middle of a run: a file size limit (EFBIG, as a full disk gives
    ENOSPC) that the output of the big bag outgrows and that of the small one does not."""
    generate(tmp_path / "in" / "big", 10, "--width", "320", "--height", "240")
    shutil.copytree(inputs / "a", tmp_path / "in" / "small")
    out = tmp_path / "out"
    limit = 1 << 20  # the small output has 0.24 MB, the big one 4.9 MB

    def limit_file_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    done = subprocess.run(
        [sys.executable, "-m", "clidd_ros.tools.bag_cli", "process", str(tmp_path / "in"),
         "--out", str(out), "--engine", "local", *fast(weights), "--max-keypoints", "1024"],
        env=dict(os.environ, PYTHONPATH=str(REPO)), cwd=REPO, capture_output=True,
        text=True, timeout=600, preexec_fn=limit_file_size)
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    rows = summary_of(out)
    assert rows["big"]["state"] == "failed" and "OSError" in rows["big"]["error"]
    assert "File too large" in rows["big"]["error"] and not (out / "big").exists()
    assert rows["small"]["state"] == "ok" and rows["small"]["frames"] == 10
    assert not list(out.glob(".*partial-*"))


def ship(folder: Path, seed: int) -> str:
    """A48 'shipped' in ``folder``: a seeded draw and its manifest entry; its sha256."""
    torch.manual_seed(seed)
    torch.save(build_model(get_config("A48")).state_dict(), folder / "A48.pt")
    sha256 = sha256_of(folder / "A48.pt")
    (folder / "manifest.json").write_text(json.dumps(
        {"variants": {"A48": {"file": "A48.pt", "sha256": sha256}}}))
    return sha256


def test_resume_redoes_outputs_of_other_shipped_weights_or_version(inputs, tmp_path,
                                                                  weights_folder, monkeypatch):
    """The shipped weights (weights ''), re-shipped between two runs, and a new version."""
    shipped = weights_folder
    first = ship(shipped, 0)
    jobs, _ = find_inputs([inputs / "a"], tmp_path / "out")
    settings = FleetSettings(ExtractorSettings(device="cpu", max_keypoints=128),
                             MatchSettings(method="mnn", threshold=0.0), threads=1)

    def resume() -> InputRow:
        return run_fleet(jobs, tmp_path / "out", settings, "local", resume=True,
                         progress=False).rows[0]

    assert resume().state == "ok"
    made = messages(jobs[0].output)
    assert resume().state == "up to date"
    second = ship(shipped, 1)
    row = resume()
    assert row.state == "ok" and row.redone == (
        f"it was made with other weights (sha256 {first[:12]}, these are {second[:12]})")
    assert messages(jobs[0].output) != made  # the new weights' features
    assert resume().state == "up to date"
    monkeypatch.setattr(fleet_resume, "__version__", "99.0")
    summary = run_fleet(jobs, tmp_path / "out", settings, "local", resume=True,
                        progress=False)
    assert summary.rows[0].redone == (
        f"it was made by clidd_ros {clidd_ros.__version__}, this is 99.0")
    assert f"redone: {inputs / 'a'}: it was made by clidd_ros" in "\n".join(summary.lines())
    assert summary_of(tmp_path / "out")["a"]["redone"] == summary.rows[0].redone


class PoisonedWorker(RayFleetWorker):
    """A worker whose process dies on any input named poison*, as a crash in a decoder or
    the OOM killer would end it."""

    def run(self, task, board):
        if task.job.name.startswith("poison"):
            os._exit(1)
        return super().run(task, board)


def test_an_input_that_kills_its_worker_fails_alone(inputs, weights, tmp_path, ray_instance):
    """One worker, the poison input first: it dies on both attempts (a fresh worker each
    time), and the two good inputs after it are done."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers lack test/
    folder = tmp_path / "in"
    generate(folder / "poison", 9)  # the longest input, so the first task
    for name in ("a", "b"):
        shutil.copytree(inputs / name, folder / name)
    jobs, _ = find_inputs([folder], tmp_path / "out")
    summary = run_fleet(jobs, tmp_path / "out", fast_settings(weights), "ray", workers=1,
                        progress=False, ray_worker_class=PoisonedWorker)
    rows = {row.name: row for row in summary.rows}
    assert [rows[name].state for name in ("poison", "a", "b")] == ["failed", "ok", "ok"]
    assert "its worker process died 2 times while processing it" in rows["poison"].error
    assert rows["a"].frames == 10 and rows["b"].frames == 14
    assert rows["a"].worker == rows["b"].worker == f"w0.2@{socket.gethostname()}"


@pytest.mark.timeout(120, method="thread")  # more GPU workers than GPUs waited forever
def test_more_gpu_workers_than_gpus_are_refused(inputs, tmp_path, capsys, ray_instance):
    code, text = process([inputs / "a", "--out", tmp_path / "o", "--engine", "ray",
                          "--device", "cuda", "--workers", "2", "--no-progress"], capsys)
    assert code == 2 and "--workers 2 on CUDA: the Ray cluster has 1 GPU" in text
    assert not (tmp_path / "o").exists()


def test_a_chunk_reads_only_its_frames_and_returns_only_new_messages(weights, tmp_path,
                                                                    monkeypatch):
    """Each chunk seeks to its first frame by log time (the chunks of a bag read it about
    once in all, not K/2 times), and sends back the features and matches it made, not
    copies of the input: the process writing the output copies the input itself."""
    jobs, _ = find_inputs([generate(tmp_path / "long", 16)], tmp_path / "out")
    tasks, frames = plan_tasks(jobs[0], fast_settings(weights), 5)
    assert frames == 32 and len(tasks) == 7  # mono + compressed per stamp, 5 frames a chunk
    read: list[str] = []
    every_message = BagReader.messages

    def counted(reader, *args, **kwargs):
        for conn, timestamp, raw in every_message(reader, *args, **kwargs):
            read.append(conn.topic)
            yield conn, timestamp, raw

    monkeypatch.setattr(BagReader, "messages", counted)
    worker = FleetWorker(fast_settings(weights), "here")
    new_topics = {f"{t}/{kind}" for t in (fixtures.MONO_TOPIC, fixtures.COMPRESSED_TOPIC)
                  for kind in ("features", "matches")}
    # chunk 1: frames 5-9, from the second image of stamp 2 (frame 4 shares its log time);
    # the last chunk: frames 30 and 31, the two images of the last stamp
    for task, expected_reads in ((tasks[1], 1 + 5), (tasks[-1], 2)):
        read.clear()
        result = worker.run(task, ProgressBoard())
        assert result.error is None
        assert len(read) == expected_reads
        assert len(result.frames) == expected_reads - task.frames.skip
        assert {topic for topic, _, _ in result.recorded.messages} <= new_topics


def test_variant_auto_is_chosen_once_per_run_and_recorded(inputs, tmp_path, monkeypatch,
                                                        ray_instance):
    """Chosen here at the first image's size, with the shipped weights, and loaded by both
    workers; the outputs record the variant chosen, not 'auto'."""
    monkeypatch.setenv("CLIDD_VARIANT_CACHE", str(tmp_path / "variant_timings.json"))
    out, params = tmp_path / "out", tmp_path / "auto.yaml"
    params.write_text("clidd_extractor:\n  ros__parameters:\n    variant: auto\n"
                      "    target_fps: 5.0\n")
    code = main(["process", str(inputs / "a"), str(inputs / "b"), "--out", str(out),
                 "--engine", "ray", "--workers", "2", "--params-file", str(params),
                 "--device", "cpu", "--max-keypoints", "128", "--method", "mnn",
                 "--threshold", "0", "--threads", "1", "--no-progress"])
    assert code == 0
    rows = summary_of(out)
    chosen = rows["_run"]["variant_choice"].split(",")[0]
    assert chosen in VARIANTS, rows["_run"]["variant_choice"]
    assert "chosen at 96x72" in rows["_run"]["variant_choice"]
    assert {rows[name]["worker"].split("@")[0] for name in ("a", "b")} == {"w0", "w1"}
    for name in ("a", "b"):
        with BagReader(out / name) as reader:
            features = [pointcloud2_to_features(reader.deserialize(raw, c.msgtype))
                        for c, _, raw in reader.messages()
                        if c.topic == f"{fixtures.MONO_TOPIC}/features"]
        metadata = (out / name / "metadata.yaml").read_text()
        assert f"clidd_variant: {chosen}" in metadata
        assert {f.variant for f in features} == {chosen}
