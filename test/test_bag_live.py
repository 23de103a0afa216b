"""Live replay over DDS: `clidd-bag play` -> clidd-extractor -> clidd-matcher (separate
processes) -> `clidd-bag record --topics` (our rclpy recorder writing with rosbags). At a
replay rate the CPU keeps up with (1.0, or lower where the extractor measured in the same test
is slow) the recorded bag must hold features for >= 95 % of the frames, identical to an offline
`clidd-bag process` run with the same settings, and the same matches for the same pairs."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from bag_helpers import BAGS, REPO, read_topic, stamp_ns

from clidd_ros import runtime
from clidd_ros.bagtools import fixtures
from clidd_ros.bagtools.process import process_bag
from clidd_ros.benchmarks import transport
from clidd_ros.model import build_model, get_config
from clidd_ros.pipeline import ExtractorSettings, MatchSettings
from msg_adapters import image_to_numpy, pointcloud2_to_features, pointcloud2_to_matches

BIN = REPO / ".venv" / "bin"
BAG_CLI = [sys.executable, "-m", "clidd_ros.tools.bag_cli"]
# Light settings so that a loaded CPU keeps up with 10 Hz; the same for both runs.
EXTRACTOR = {"device": "cpu", "max_keypoints": 256, "max_image_size": 160}
MATCHER = {"method": "mnn", "threshold": 0.0}
RATE_HZ = fixtures.FIXTURES["planar_flight"][2]
# The live run shares the CPUs among four processes (player, extractor, matcher, recorder) on
# top of the load the measurement already sees: a frame period of 4x the extractor's own time
# per frame keeps it from being overwritten by the next one.
HEADROOM = 4.0

pytestmark = pytest.mark.slow


def ros_params(values: dict) -> list[str]:
    args = ["--ros-args"]
    for key, value in values.items():
        args += ["-p", f"{key}:={value}"]
    return args


def start(args, env, log_path):
    log = open(log_path, "w")  # closed with the process in stop_all
    proc = subprocess.Popen([str(a) for a in args], stdout=log, stderr=subprocess.STDOUT,
                            env=env, cwd=REPO, text=True)
    proc.log_file = log
    return proc


def stop_all(processes) -> None:
    for proc in processes:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc in processes:
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.log_file.close()


def wait_for_text(path, text, proc, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in path.read_text():
            return
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    pytest.fail(f"{path.name}: no '{text}' within {timeout} s:\n{path.read_text()[-2000:]}")


def warm_throughput(settings: ExtractorSettings) -> float:
    """Frames per second of an extractor with ``settings`` on the bag's images, after warm-up."""
    extractor = settings.build()
    images = [image_to_numpy(m).copy() for _, m in read_topic(BAGS / "planar_flight",
                                                              fixtures.MONO_TOPIC)]
    for image in images[:2]:
        extractor(image)
    start = time.perf_counter()
    for image in images:
        extractor(image)
    return len(images) / (time.perf_counter() - start)


def replay_rate(offline_fps: float) -> float:
    """The bag's rate scaled down so that a frame period is HEADROOM x the extractor's time per
    frame; 0.05 at least (20 frames in 40 s), 1.0 at most."""
    return min(1.0, max(0.05, offline_fps / (HEADROOM * RATE_HZ)))


def test_live_replay_matches_offline(tmp_path, ros_domain_id):
    for tool in ("clidd-extractor", "clidd-matcher"):
        if not (BIN / tool).exists():
            pytest.skip(f"{BIN / tool} is not installed (pip install -e .)")
    weights = tmp_path / "A48_test.pt"  # random weights, but the same in every process
    torch.manual_seed(0)
    torch.save(build_model(get_config("A48")).state_dict(), weights)
    offline_fps = warm_throughput(ExtractorSettings(weights=str(weights), **EXTRACTOR))
    rate = replay_rate(offline_fps)
    period_s = 1.0 / (RATE_HZ * rate)
    idle_s = max(5.0, 3 * period_s)  # the recorder stops this long after the last message
    mono = fixtures.MONO_TOPIC
    offline = tmp_path / "offline"
    summary = process_bag(BAGS / "planar_flight", offline, [mono],
                          ExtractorSettings(weights=str(weights), **EXTRACTOR),
                          MatchSettings(**MATCHER), progress=False)
    assert summary.topics[mono].frames == 20

    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    live = tmp_path / "live"
    processes = []
    try:
        recorder = start([*BAG_CLI, "record", live, "--topics", "/features", "/matches",
                          "--idle-timeout", str(idle_s),
                          "--discovery-timeout", "90"], env,
                         tmp_path / "recorder.log")
        processes.append(recorder)
        processes.append(start([BIN / "clidd-extractor", *ros_params(
            {**EXTRACTOR, "weights": weights})], env, tmp_path / "extractor.log"))
        processes.append(start([BIN / "clidd-matcher", *ros_params(MATCHER)], env,
                               tmp_path / "matcher.log"))
        wait_for_text(tmp_path / "recorder.log", "recording", recorder, 120)
        # The recorder's readers have the writers; the writers must have the readers too
        # (DDS matches each end on its own: a CI run lost frames 0-17 of /features to that).
        wait_for_text(tmp_path / "extractor.log", "/features: matched with 2 subscribers",
                      processes[1], 60)
        wait_for_text(tmp_path / "matcher.log", "/matches: matched with 1 subscriber",
                      processes[2], 60)
        player = subprocess.run(
            [*BAG_CLI, "play", str(BAGS / "planar_flight"), "--topics", mono, "--remap",
             f"{mono}:=/image", "--wait-for-subscribers", "30", "--rate", str(rate),
             # the player's writer has the extractor's reader; the delay is for the other end
             "--start-delay", "3"],
            env=env, cwd=REPO, capture_output=True, text=True, timeout=120 + 20 * period_s)
        assert player.returncode == 0, player.stderr
        assert "/image 20" in player.stdout
        recorder.wait(timeout=60 + idle_s)
        assert recorder.returncode == 0, (tmp_path / "recorder.log").read_text()
    finally:
        stop_all(processes)

    reference = {stamp_ns(m.header): pointcloud2_to_features(m)
                 for _, m in read_topic(offline, f"{mono}/features")}
    received = {stamp_ns(m.header): pointcloud2_to_features(m)
                for _, m in read_topic(live, "/features")}
    assert len(reference) == 20
    stamps = sorted(reference)
    share = len(received.keys() & reference.keys()) / len(reference)
    missing = [stamps.index(s) for s in stamps if s not in received]
    print(f"live replay at rate {rate:.2f}: features for {share:.0%} of the frames (missing "
          f"{missing}); the extractor alone runs at {offline_fps:.1f} frames/s here")
    # How many frames arrived is the bar at the end; first: what arrived is what the offline
    # run computed for the same frames.
    assert received and received.keys() <= reference.keys(), sorted(received)
    for stamp, features in received.items():
        np.testing.assert_allclose(features.keypoints, reference[stamp].keypoints, atol=1e-3)
        np.testing.assert_allclose(features.descriptors, reference[stamp].descriptors,
                                   atol=1e-4)

    offline_pairs = {(m.stamp0, m.stamp1): m for m in (
        pointcloud2_to_matches(msg) for _, msg in read_topic(offline, f"{mono}/matches"))}
    live_matches = [pointcloud2_to_matches(msg) for _, msg in read_topic(live, "/matches")]
    same_pairs = [m for m in live_matches if (m.stamp0, m.stamp1) in offline_pairs]
    assert same_pairs, "no live matches pair the same frames as the offline run"
    for m in same_pairs:
        ref = offline_pairs[m.stamp0, m.stamp1]
        np.testing.assert_array_equal(m.indices0, ref.indices0)
        np.testing.assert_array_equal(m.indices1, ref.indices1)
    logs = "\n".join((tmp_path / f"{name}.log").read_text()[-1500:]
                     for name in ("extractor", "matcher", "recorder"))
    assert share >= 0.95, (f"missing frames {missing} at rate {rate:.2f} ({offline_fps:.1f} "
                           f"frames/s measured); the logs:\n{logs}")


def play_into_recorder(bag: Path, topics: list[str], out: Path, env: dict, log: Path,
                       *play_args: str) -> None:
    """`clidd-bag play` of ``topics`` into one `clidd-bag record --topics` process that writes
    ``out`` and ends 3 s after the last message."""
    recorder = start([*BAG_CLI, "record", out, "--topics", *topics, "--idle-timeout", "3"],
                     env, log)
    try:
        player = subprocess.run([*BAG_CLI, "play", str(bag), "--topics", *topics, *play_args],
                                env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
        assert player.returncode == 0, player.stderr
        recorder.wait(timeout=60)
    finally:
        stop_all([recorder])
    assert recorder.returncode == 0, log.read_text()


def test_play_publishes_recorded_bytes_with_recorded_timing(tmp_path, ros_domain_id):
    """play -> our recorder, no nodes: every message arrives byte for byte, spaced by the
    recorded period / rate; the images use sensor-data QoS (the recorder follows it)."""
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    topics = [fixtures.POSE_TOPIC, fixtures.MONO_TOPIC]
    out = tmp_path / "echo"
    # the recorder starts beside the player: wait for its image reader, then give its pose
    # reader (made at the same time) the start delay
    play_into_recorder(BAGS / "planar_flight", topics, out, env, tmp_path / "recorder.log",
                       "--rate", "2", "--wait-for-subscribers", "60", "--start-delay", "3")
    for topic in topics:
        sent = read_topic(BAGS / "planar_flight", topic)
        got = read_topic(out, topic)
        assert len(got) == len(sent) == 20
        assert [stamp_ns(m.header) for _, m in got] == [stamp_ns(m.header) for _, m in sent]
        spacing = np.median(np.diff([t for t, _ in got])) * 1e-9
        assert spacing == pytest.approx(0.1 / 2, abs=0.02)
    images = [m for _, m in read_topic(out, fixtures.MONO_TOPIC)]
    original = [m for _, m in read_topic(BAGS / "planar_flight", fixtures.MONO_TOPIC)]
    assert all(np.array_equal(a.data, b.data) for a, b in zip(images, original))


def test_play_waits_for_as_many_readers_as_it_is_told(tmp_path, ros_domain_id):
    """--subscribers 2: one reader does not stand in for two (a demo's monitor matched first
    while the extractor's reader came seconds later and missed the first frames). With one
    recorder the player waits its whole timeout and says who is missing; with two it plays
    as soon as both are matched, and each records every frame."""
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    mono = fixtures.MONO_TOPIC

    def replay(recorders: int, wait_s: int) -> tuple[str, list[Path]]:
        outs = [tmp_path / f"{recorders}_{i}" for i in range(recorders)]
        procs = [start([*BAG_CLI, "record", out, "--topics", mono, "--idle-timeout", "3"], env,
                       tmp_path / f"{out.name}.log") for out in outs]
        try:
            player = subprocess.run(
                [*BAG_CLI, "play", str(BAGS / "planar_flight"), "--topics", mono,
                 "--wait-for-subscribers", str(wait_s), "--subscribers", "2",
                 "--start-delay", "2"],
                env=env, cwd=REPO, capture_output=True, text=True, timeout=wait_s + 60)
            assert player.returncode == 0, player.stderr
            for proc in procs:
                proc.wait(timeout=60)
        finally:
            stop_all(procs)
        return player.stdout, outs

    said, (alone,) = replay(1, 8)
    assert f"warning: subscribers missing after 8.0 s on {mono} (1 of 2); playing anyway" \
        in said, said
    assert len(read_topic(alone, mono)) == 20
    said, outs = replay(2, 120)
    assert "subscribed after" in said and "missing" not in said, said
    assert [len(read_topic(out, mono)) for out in outs] == [20, 20]


@pytest.mark.skipif(not runtime.shm_has_room(),
                    reason="/dev/shm has too little room for the Fast DDS profile")
def test_play_carries_every_frame_of_a_vga_colour_bag(tmp_path, ros_domain_id):
    """640x480 rgb8 (900 KiB a frame, over Fast DDS's default 512 KiB shared-memory segment):
    the player's own Fast DDS profile carries every frame to a recorder in another process.
    With Fast DDS's defaults (CLIDD_FASTDDS_PROFILE=0) this test recorded 16, 11 and 3 of the
    20 frames in three runs on the 2-core development VM."""
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    for index, (_, msg) in enumerate(read_topic(BAGS / "planar_flight", fixtures.MONO_TOPIC)):
        gray = cv2.resize(image_to_numpy(msg), (640, 480))
        cv2.imwrite(str(frames / f"{index:03d}.png"), cv2.merge([gray, gray // 2, 255 - gray]))
    env = {key: value for key, value in os.environ.items()
           if key not in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE",
                          "CLIDD_FASTDDS_PROFILE")}
    env.update(PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    topic = "/camera/image_raw"
    subprocess.run([*BAG_CLI, "record", tmp_path / "vga", "--images", frames, "--encoding",
                    "rgb8", "--rate", "30"], env=env, cwd=REPO, check=True, capture_output=True)
    out = tmp_path / "echo"
    play_into_recorder(tmp_path / "vga", [topic], out, env, tmp_path / "recorder.log",
                       "--wait-for-subscribers", "60", "--start-delay", "2")
    got = read_topic(out, topic)
    sent = read_topic(tmp_path / "vga", topic)
    assert (sent[0][1].width, sent[0][1].height, sent[0][1].encoding) == (640, 480, "rgb8")
    assert len(got) == len(sent) == 20, (tmp_path / "recorder.log").read_text()
    assert all(np.array_equal(a.data, b.data) for (_, a), (_, b) in zip(got, sent))


def test_record_counts_every_frame_it_did_not_get(tmp_path, ros_domain_id):
    """A VGA rgb8 camera outside the project (Fast DDS defaults, which lose most such frames
    on the way): each frame between the first and the last recorded is either in the bag or
    in the recorder's count of frames lost before reaching it, and the warning says why."""
    topic = "/camera/image_raw"
    camera = start([sys.executable, "-c", transport.CAMERA, topic, "60", "640", "480", "20"],
                   transport.camera_env("default"), tmp_path / "camera.log")
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    try:
        recorder = subprocess.run(
            [*BAG_CLI, "record", tmp_path / "cam", "--topics", topic, "--idle-timeout", "3"],
            env=env, cwd=REPO, capture_output=True, text=True,
            timeout=120)
        camera.wait(timeout=60)
    finally:
        stop_all([camera])
    assert recorder.returncode == 0, recorder.stderr
    got = [int(m.header.frame_id) for _, m in read_topic(tmp_path / "cam", topic)]
    said = recorder.stdout
    lost = [int(n) for n in re.findall(r"lost before reaching the recorder \(DDS sequence "
                                       r"gaps\): /camera/image_raw (\d+)", said)] or [0]
    assert got == sorted(got) and len(got) >= 1, said
    assert len(got) + lost[0] == got[-1] - got[0] + 1, (got, said)
    if lost[0]:
        assert "warning: /camera/image_raw: " in said and "messages of 900 KiB" in said, said


def test_play_refuses_fewer_than_one_subscriber():
    from clidd_ros.bagio import BagError
    from clidd_ros.rosio.bags import play

    with pytest.raises(BagError, match="--subscribers must be at least 1, got 0"):
        play(BAGS / "planar_flight", wait_for_subscribers=1, subscribers=0)


def exit_counts(log_text: str, prog: str) -> dict[str, int]:
    """The counters of a node's exit line (`<prog>: stopped; counted received 20, ...`)."""
    line = next(line for line in log_text.splitlines() if line.startswith(f"{prog}: stopped"))
    return {name: int(value) for name, value in
            (item.rsplit(" ", 1) for item in line.split("counted ", 1)[1].split(", "))}


def test_replay_on_a_new_machine_loses_no_frame(tmp_path, ros_domain_id):
    """A fresh HOME (no backend or variant timings, no engine graphs) and backend auto free to
    time the installed engines, as on a new machine: with warmup_size the extractor makes its
    choices and warms up before it subscribes, the player waits for that subscription, and
    every frame of the bag is received and processed."""
    home = tmp_path / "home"
    home.mkdir()
    caches = ("CLIDD_CPU_BACKEND", "XDG_CACHE_HOME", "CLIDD_BACKEND_CACHE",
              "CLIDD_VARIANT_CACHE", "ROS_HOME", "ROS_LOG_DIR")
    env = {key: value for key, value in os.environ.items() if key not in caches}
    env.update(HOME=str(home), PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    rate = replay_rate(warm_throughput(ExtractorSettings(**EXTRACTOR)))  # shipped A48
    mono = fixtures.MONO_TOPIC
    extractor = start([sys.executable, "-m", "clidd_ros.nodes.extractor_node",
                       *ros_params({**EXTRACTOR, "warmup_size": "[320, 240]"}),
                       "-r", f"image:={mono}"], env, tmp_path / "extractor.log")
    try:
        player = subprocess.run(
            [*BAG_CLI, "play", str(BAGS / "planar_flight"),
             "--topics", mono, "--wait-for-subscribers", "300", "--start-delay", "2",
             "--rate", str(rate)],
            env=env, cwd=REPO, capture_output=True, text=True, timeout=400)
        assert player.returncode == 0 and f"{mono} 20" in player.stdout, player.stderr
        assert "subscribers missing" not in player.stdout + player.stderr
        assert "subscribed after" in player.stdout  # it waited for the warm-up
        time.sleep(3)  # the last frame's extraction
    finally:
        stop_all([extractor])
    log = (tmp_path / "extractor.log").read_text()
    assert extractor.returncode == 0, log
    counts = exit_counts(log, "clidd-extractor")
    assert counts == {"received": 20, "processed": 20, "lost_in_transport": 0, "malformed": 0,
                      "dropped": 0, "failed": 0}, f"at rate {rate:.2f}:\n{log[-3000:]}"
    assert "backend auto at" in log  # the engines were timed: nothing was cached
    assert log.index("ready: A48") < log.index(f"{mono}: matched with 1 publisher"), log

