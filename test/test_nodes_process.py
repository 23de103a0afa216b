"""Extractor and matcher as separate processes (the installed console scripts), over DDS."""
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

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import Image, PointCloud2  # noqa: E402
from test_nodes import (  # noqa: E402
    TIMEOUT,
    image_msg,
    publish_until,
    publish_until_answered,
    refuse_pairs,
    scene,
    shifted_crops,
    wait_for_diagnostics,
    wait_until,
)

from msg_adapters import pointcloud2_to_features, pointcloud2_to_matches  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WEIGHTS_DIR = REPO / "clidd_ros" / "weights"
BIN = Path(sys.executable).parent
RANDOM_CPU = ["-p", "weights:=random", "-p", "device:=cpu"]
RELIABLE_QOS = ["-p", "qos_reliability:=reliable", "-p", "qos_depth:=10"]


class NodeProcess:
    """A node started from its console script; output goes to files (never a full pipe)."""

    def __init__(self, script: str, ros_args: list[str], tmp_path: Path):
        self.log = tmp_path / f"{script}-{time.monotonic_ns()}.log"
        self._log_file = open(self.log, "w")
        self.proc = subprocess.Popen([str(BIN / script), "--ros-args", *ros_args],
                                     stdout=self._log_file, stderr=subprocess.STDOUT,
                                     env=os.environ.copy())

    def output(self) -> str:
        return self.log.read_text()

    def rss_kib(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    def stop(self, sig=signal.SIGINT, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._log_file.close()


@pytest.fixture
def spawn(tmp_path):
    started: list[NodeProcess] = []

    def start(script: str, *ros_args: str) -> NodeProcess:
        started.append(NodeProcess(script, list(ros_args), tmp_path))
        return started[-1]

    yield start
    for process in started:
        process.stop(signal.SIGKILL)


@pytest.mark.parametrize("script", ["clidd-extractor", "clidd-matcher"])
def test_help_needs_no_dds(script):
    env = dict(os.environ, RMW_IMPLEMENTATION="rmw_that_does_not_exist")
    done = subprocess.run([str(BIN / script), "--help"], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "Parameters" in done.stdout and "qos_reliability" in done.stdout
    assert "max_keypoints" in done.stdout if script == "clidd-extractor" else \
        "slop" in done.stdout


@pytest.mark.parametrize("args,words", [
    (["-p", "weights:=/nonexistent/A48.pt", "-p", "device:=cpu"], "/nonexistent/A48.pt"),
    (["-p", "weights:=random", "-p", "variant:=Q7"], "Q7"),
    (["-p", "weights:=random", "-p", "max_keypoints:=0"], "max_keypoints"),
    (["-p", f"weights:={WEIGHTS_DIR / 'M64.pt'}", "-p", "device:=cpu"],
     "this is an M64 checkpoint, not A48; set variant:=M64"),
    (["-p", f"weights:={WEIGHTS_DIR}", "-p", "device:=cpu"], "is a directory"),
    (["-p", f"weights:={WEIGHTS_DIR / 'manifest.json'}", "-p", "device:=cpu"],
     "is not a PyTorch checkpoint"),
])
def test_extractor_refuses_to_start_with_clear_error(spawn, ros_domain_id, args, words):
    node = spawn("clidd-extractor", *args)
    assert node.proc.wait(120) == 2, node.output()
    assert words in node.output() and "Traceback" not in node.output()


@pytest.mark.parametrize("script,args,topic,theirs,hint", [
    # A compressed camera topic remapped onto the raw `image`.
    ("clidd-extractor", RANDOM_CPU, "/cam/image_raw/compressed", "CompressedImage",
     "for compressed images set transport:=compressed, and remap image/compressed"),
    # Images remapped onto the matcher's features.
    ("clidd-matcher", [], "/cam/image_raw", "Image",
     "remap it to a topic of sensor_msgs/msg/PointCloud2"),
])
def test_a_topic_of_another_type_is_named_once(ros, spawn, script, args, topic, theirs, hint):
    """DDS never connects a publisher and a subscription of different message types, and
    says nothing; the node does, once."""
    import sensor_msgs.msg

    subscribed = "image" if script == "clidd-extractor" else "features"
    node = spawn(script, *args, "-r", f"{subscribed}:={topic}")
    ros.probe.create_publisher(getattr(sensor_msgs.msg, theirs), topic, 10)
    ours = "Image" if script == "clidd-extractor" else "PointCloud2"
    said = (f"{topic}: published as sensor_msgs/msg/{theirs}, but this node takes "
            f"sensor_msgs/msg/{ours}: DDS never connects the two, nothing arrives; {hint}")
    assert wait_until(lambda: said in node.output()), node.output()
    time.sleep(2.5)  # another check: said once, not each time
    assert node.output().count(said) == 1
    assert node.stop() == 0


def test_a_peer_whose_qos_cannot_match_is_named_with_the_setting(ros, spawn):
    """A best-effort camera and a reliable extractor never connect; neither does a subscriber
    that asks for transient-local features: the node says so and what to set."""
    from rclpy.qos import DurabilityPolicy, QoSProfile

    node = spawn("clidd-extractor", *RANDOM_CPU, *RELIABLE_QOS)
    ros.probe.create_publisher(Image, "image", qos_profile_sensor_data)
    ros.probe.create_subscription(PointCloud2, "features", lambda msg: None, QoSProfile(
        depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    camera = ("/image: a publisher offers QoS this node cannot take (RELIABILITY): nothing "
              "arrives from it; it publishes best effort (as camera drivers do) and this node "
              "asks for reliable: set qos_reliability:=best_effort")
    latched = ("/features: a subscriber asks for QoS this node does not offer (DURABILITY): it "
               "gets nothing from it")
    assert wait_until(lambda: camera in node.output() and latched in node.output()), \
        node.output()
    assert "offering incompatible QoS" not in node.output()  # rclpy's own line, replaced
    assert node.stop() == 0


def test_cuda_without_gpu_is_a_clear_start_up_error(spawn, ros_domain_id):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    node = spawn("clidd-extractor", "-p", "weights:=random", "-p", "device:=cuda")
    assert node.proc.wait(120) == 2
    assert "CUDA is not available" in node.output() and "Traceback" not in node.output()


def run_without_shipped_weights(tmp_path: Path, module: str,
                                *args: str) -> subprocess.CompletedProcess:
    """``module``'s main in its own process whose shipped-weights folder is an empty one: a
    checkout before any weights were shipped, without touching the real folder."""
    empty = tmp_path / "no_weights"
    empty.mkdir()
    code = ("import sys; from pathlib import Path; import clidd_ros.model.weights as w; "
            f"w.WEIGHTS_DIR = Path({str(empty)!r}); w.MANIFEST = w.WEIGHTS_DIR / 'manifest.json'; "
            f"from {module} import main; sys.exit(main())")
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env=os.environ.copy(), timeout=120)


def test_shipped_weights_missing_names_the_file(tmp_path, ros_domain_id):
    done = run_without_shipped_weights(tmp_path, "clidd_ros.nodes.extractor_node",
                                       "--ros-args", "-p", "device:=cpu")
    output = done.stdout + done.stderr
    assert done.returncode == 2, output
    assert str(tmp_path / "no_weights" / "A48.pt") in output and "Traceback" not in output


def test_extractor_process_remap_namespace_params_file(ros, spawn):
    """--params-file with every default, -p overrides, remapping and a namespace; bgr8 in;
    a variant switch through the parameter service; SIGINT ends it with status 0."""
    node = spawn("clidd-extractor", "--params-file", str(REPO / "config/extractor.yaml"),
                 *RANDOM_CPU, "-p", "max_keypoints:=100", "-r", "__ns:=/robot",
                 "-r", "image:=/cam/image_raw")
    features = ros.collect(PointCloud2, "/robot/features")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(Image, "/cam/image_raw", qos_profile_sensor_data)
    ros.wait_for_publisher("/robot/features")
    bgr = np.repeat(scene()[:, :, None], 3, axis=2)
    publish_until(pub, image_msg(bgr, "bgr8", sec=3, frame_id="cam"), features)
    decoded = pointcloud2_to_features(features[-1])
    assert decoded.stamp == (3, 500) and decoded.frame_id == "cam"
    assert 0 < len(decoded.keypoints) <= 100 and decoded.descriptors.shape[1] == 48

    result = ros.set_parameters("/robot/clidd_extractor", [Parameter("variant", value="N64")])
    assert result.successful, result.reason
    answer = publish_until_answered(pub, image_msg(bgr, "bgr8", sec=4), features)
    assert pointcloud2_to_features(answer).descriptors.shape[1] == 64
    values = wait_for_diagnostics(diagnostics, "extractor",
                                  lambda v: v.get("variant") == "N64")
    assert values["device"] == "cpu"
    assert node.stop(signal.SIGINT) == 0, node.output()
    assert "none of its sections" not in node.output()  # /** is every node's section


def test_extractor_process_burst_memory_and_sigterm(ros, spawn):
    node = spawn("clidd-extractor", *RANDOM_CPU, "-p", "diagnostics_period:=0.2")
    features = ros.collect(PointCloud2, "features", 200)
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    image = scene(240, 320)
    publish_until(pub, image_msg(image, "mono8", sec=0), features)
    primed = len(features)
    rss = []
    sent = 0
    for burst in range(3):  # the first burst warms up; RSS after it is the reference
        first = 100 * burst + 1
        for sec in range(first, first + 100):
            pub.publish(image_msg(image, "mono8", sec=sec))
        sent += 100
        # Best-effort: DDS may lose the newest itself; it is sent again (counted) until processed.
        deadline = time.monotonic() + TIMEOUT
        while not wait_until(lambda last=first + 99: any(
                (msg.header.stamp.sec == last) for msg in features[-3:]), 5.0):
            assert time.monotonic() < deadline, "newest not processed"
            pub.publish(image_msg(image, "mono8", sec=first + 99))
            sent += 1
        rss.append(node.rss_kib())
    values = wait_for_diagnostics(
        diagnostics, "extractor",
        lambda v: int(v.get("received", 0)) + int(v.get("lost_in_transport", 0)) == primed + sent)
    assert int(values["dropped"]) + int(values["lost_in_transport"]) > 0
    assert int(values["processed"]) < 300
    assert rss[2] - rss[0] < 20 * 1024, f"RSS grew: {rss} KiB"
    assert node.stop(signal.SIGTERM) == 0, node.output()
    # The process-wide settings that keep a burst cheap are applied and said (clidd_ros.runtime).
    assert "glibc malloc: mmap threshold" in node.output()
    assert "GIL switch interval 0.5 ms" in node.output()


def test_extractor_and_matcher_processes_chain(ros, spawn):
    """Image -> extractor process -> matcher process -> matches; malformed input on the way."""
    # Reliable on both hops: the malformed image and frame 2 are sent once (exact counts, and a
    # copy of frame 2 would pair 2 with 2), so DDS must not lose them.
    extractor = spawn("clidd-extractor", *RANDOM_CPU, *RELIABLE_QOS)
    matcher = spawn("clidd-matcher", "--params-file", str(REPO / "config/matcher.yaml"),
                    *RELIABLE_QOS)
    matches = ros.collect(PointCloud2, "matches")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    pub = ros.publisher(Image, "image", 10)
    ros.wait_for_publisher("matches")
    assert wait_until(lambda: ros.probe.count_subscribers("features") >= 1)
    publish_until(pub, image_msg(scene(seed=1), "mono8", sec=1), matches)
    bad = image_msg(scene(), "mono8")
    bad.encoding = "16UC7"
    pub.publish(bad)
    # counted before frame 2 is sent: the worker keeps only the newest
    wait_for_diagnostics(diagnostics, "extractor", lambda v: int(v.get("malformed", 0)) == 1)
    count = len(matches)
    pub.publish(image_msg(scene(seed=2), "mono8", sec=2))
    assert wait_until(lambda: len(matches) > count), matcher.output()
    decoded = pointcloud2_to_matches(matches[-1])
    assert decoded.stamp0 == (1, 500) and decoded.stamp1 == (2, 500)
    wait_for_diagnostics(diagnostics, "matcher", lambda v: int(v.get("matched", 0)) >= 1)
    assert extractor.proc.poll() is None and matcher.proc.poll() is None
    assert matcher.stop() == 0 and extractor.stop() == 0
    # Each end of each connection is logged, and the counts once more at exit.
    assert "/image: matched with 1 publisher" in extractor.output()
    assert re.search(r"/features: matched with [12] subscribers?\n", extractor.output())
    assert "/features: matched with 1 publisher" in matcher.output()
    assert "/matches: matched with 1 subscriber" in matcher.output()
    summary = re.search(r"clidd-extractor: stopped; counted received (\d+), processed (\d+), "
                        r"lost_in_transport \d+, malformed (\d+)", extractor.output())
    assert summary, extractor.output()
    received, processed, malformed = map(int, summary.groups())
    assert malformed == 1 and received >= processed + malformed >= 3
    assert re.search(r"clidd-matcher: stopped; counted received \d+, matched [1-9]",
                     matcher.output()), matcher.output()


def test_matcher_process_warns_once_on_mismatched_dimensions(ros, spawn):
    matcher = spawn("clidd-matcher", "-p", "mode:=pair")
    matches = ros.collect(PointCloud2, "matches")
    diagnostics = ros.collect(DiagnosticArray, "/diagnostics")
    left = ros.publisher(PointCloud2, "features0", qos_profile_sensor_data)
    right = ros.publisher(PointCloud2, "features1", qos_profile_sensor_data)
    (kp0, d0), (kp1, d1) = shifted_crops(dim=64)
    refuse_pairs(left, right, diagnostics, (kp0, d0[:, :48], "A48"), (kp1, d1, "N64"))
    assert matches == [] and matcher.proc.poll() is None
    assert matcher.stop() == 0
    assert matcher.output().count("descriptor dimensions differ") == 1, matcher.output()


def test_demo_on_a_generated_bag(ros_domain_id, tmp_path):
    """The demo end to end on a small generated planar bag (random weights: the shipped
    ones may not exist yet; `make demo` itself insists on them)."""
    from clidd_ros.bagtools import fixtures

    bag = fixtures.generate("planar_flight", tmp_path / "bag", frames=6, rate_hz=5.0)
    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, "-m", "clidd_ros.tools.demo", "--bag", str(bag),
                           "--out", str(out), "--weights", "random"], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "summary" in done.stdout and "frames in 6" in done.stdout
    assert str(out.resolve()) in done.stdout
    # The extractor chose its backend (pinned to torch in the suite) and warmed up at the bag's
    # size before it subscribed.
    assert re.search(r"^extractor ready: A48, backend torch, warmed up at 320x240 in ",
                     done.stdout, re.MULTILINE), done.stdout
    # Every frame came out: the player waited for both readers (the extractor's and the
    # demo's own) before it played.
    assert "frames out 6," in done.stdout and "drops: 0 frames" in done.stdout, done.stdout
    assert "never reached the extractor 0;" in done.stdout, done.stdout
    assert re.search(r"^frame +\d+: +\d+ keypoints", done.stdout, re.MULTILINE), done.stdout
    assert (out / "features_matches" / "metadata.yaml").is_file()
    from clidd_ros.bagio import BagReader

    with BagReader(out / "features_matches") as reader:
        counts = {name: summary.count for name, summary in reader.topics().items()}
    assert counts["/clidd_demo/features"] >= 1
    if counts.get("/clidd_demo/matches", 0):
        assert (out / "matches.png").is_file()
        # what the matcher node adds to the features' latency
        assert re.search(r"latency features -> matches p50 \d+\.\d ms", done.stdout), done.stdout


def test_demo_refuses_without_shipped_weights(tmp_path, ros_domain_id):
    done = run_without_shipped_weights(tmp_path, "clidd_ros.tools.demo")
    assert done.returncode == 2, done.stderr
    assert str(tmp_path / "no_weights" / "A48.pt") in done.stderr


@pytest.mark.parametrize("script", ["clidd-extractor", "clidd-matcher", "clidd-vo"])
@pytest.mark.parametrize("fault", ["missing", "broken", "rcl_refuses", "directory",
                                   "no_parameters"])
def test_unusable_params_file_is_one_line_and_exit_2(script, fault, tmp_path, ros_domain_id):
    path = {"missing": tmp_path / "nope.yaml", "broken": tmp_path / "broken.yaml",
            "rcl_refuses": tmp_path / "mixed.yaml", "directory": tmp_path,
            "no_parameters": tmp_path / "camera.yaml"}[fault]
    if fault == "no_parameters":  # YAML, but not a parameters file (rcl takes it silently)
        path.write_text("image_width: 640\nimage_height: 480\ncamera_name: usb_cam\n")
    if fault == "broken":
        path.write_text("/**:\n  ros__parameters:\n    max_keypoints: [1, 2\n")
    if fault == "rcl_refuses":  # YAML, but rcl takes no array of mixed types
        path.write_text("/**:\n  ros__parameters:\n    max_keypoints: [1, \"x\"]\n")
    done = subprocess.run([str(BIN / script), "--ros-args", "--params-file", str(path)],
                          capture_output=True, text=True, env=os.environ.copy(), timeout=120)
    output = (done.stdout + done.stderr).strip()
    assert done.returncode == 2, output
    assert len(output.splitlines()) == 1, output
    assert output.startswith(f"{script}: cannot start: --params-file {path}: "), output
    reason = {"missing": "no such file", "broken": "not valid YAML at line 4",
              "rcl_refuses": "not a valid parameters file (Sequence should be of same type",
              "directory": "is a directory", "no_parameters": "holds no ros__parameters"}[fault]
    assert reason in output


@pytest.mark.parametrize(("section", "ros_args", "node_name"), [
    ("extractor", [], "/clidd_extractor"),  # the executable's name, not the node's
    ("clidd_extractor", ["-r", "__ns:=/robot"], "/robot/clidd_extractor"),
])
def test_a_params_file_for_another_node_is_named(section, ros_args, node_name, spawn,
                                                 tmp_path, ros_domain_id):
    """rcl sets nothing from a file none of whose sections is the node, without a word: the
    node says so once, with the name the section needs, and runs."""
    path = tmp_path / "params.yaml"
    path.write_text(f"{section}:\n  ros__parameters:\n    max_keypoints: 100\n")
    node = spawn("clidd-extractor", "--params-file", str(path), *RANDOM_CPU, *ros_args)
    line = (f"--params-file {path}: none of its sections (/{section}) is this node, "
            f"{node_name}, so none of its values are set; name the section {node_name} or /**")
    assert wait_until(lambda: line in node.output(), timeout=TIMEOUT), node.output()
    assert "max_keypoints 1024" in node.output()  # the file's 100 did not apply
    assert node.stop(signal.SIGINT) == 0, node.output()
    assert node.output().count(line) == 1, node.output()


@pytest.mark.parametrize(("value", "reason"), [
    ("warmup_size:=640x480", 'parameter warmup_size: "640x480" is a string, it takes a list of '
                             "integers (its default: warmup_size:=[0, 0])"),
    ("warmup_size:=[]", "parameter warmup_size: an empty value has no type; it takes a list of "
                        "integers"),
    ("max_keypoints:=true", "parameter max_keypoints: true is a boolean, it takes an integer"),
    ("max_keypoints:=-5", "parameter max_keypoints: -5 is out of its range 1 … 65536"),
    ("nms_radius:=1.5", "parameter nms_radius: 1.5 is a decimal number, it takes an integer"),
])
def test_a_value_of_the_wrong_type_is_one_line_and_exit_2(value, reason, ros_domain_id):
    done = subprocess.run([str(BIN / "clidd-extractor"), "--ros-args", "-p", value],
                          capture_output=True, text=True, env=os.environ.copy(), timeout=120)
    errors = done.stderr.strip()
    assert done.returncode == 2, done.stdout + errors
    assert len(errors.splitlines()) == 1 and "Traceback" not in done.stdout, errors
    assert errors.startswith(f"clidd-extractor: cannot start: {reason}"), errors


def wait_for_output(node: NodeProcess, text: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while text not in node.output():
        assert node.proc.poll() is None, f"exited {node.proc.returncode}:\n{node.output()}"
        assert time.monotonic() < deadline, f"no {text!r} within {timeout} s:\n{node.output()}"
        time.sleep(0.1)


# Every variant is timed (the budget is met by all of them): the longest timing there is.
AUTO_ALL = (*RANDOM_CPU, "-p", "variant:=auto", "-p", "latency_budget_ms:=100000.0",
            "-p", "max_keypoints:=256")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_start_up_timing_stops_it_cleanly(spawn, ros_domain_id, tmp_path,
                                                        monkeypatch, sig):
    monkeypatch.setenv("CLIDD_VARIANT_CACHE", str(tmp_path / "timings.json"))  # time afresh
    node = spawn("clidd-extractor", *AUTO_ALL, "-p", "warmup_size:=[320, 240]")
    wait_for_output(node, "variant auto: timing 9 variants at 320x240")
    assert node.stop(sig) == 0, node.output()
    output = node.output()
    assert f"clidd-extractor: stopped by {sig.name} while starting" in output, output
    assert "<- chosen" not in output and "ready:" not in output  # the timing was cut short
    assert "Traceback" not in output and "context is invalid" not in output, output


def test_sigint_during_first_image_timing_counts_a_drop_not_a_failure(ros, spawn, tmp_path,
                                                                      monkeypatch):
    """No warmup_size: the first image starts the timing; Ctrl-C then ends it between two
    calls, and that frame is a drop (it was published to nobody: the context is gone)."""
    monkeypatch.setenv("CLIDD_VARIANT_CACHE", str(tmp_path / "timings.json"))
    node = spawn("clidd-extractor", *AUTO_ALL)
    wait_for_output(node, "but not ready")  # said loudly at start-up
    pub = ros.publisher(Image, "image", qos_profile_sensor_data)
    ros.wait_for_publisher("features")
    deadline = time.monotonic() + 60
    while "variant auto: timing 9 variants" not in node.output():
        assert time.monotonic() < deadline, node.output()
        pub.publish(image_msg(scene(240, 320), "mono8"))
        time.sleep(0.3)
    assert node.stop(signal.SIGINT) == 0, node.output()
    output = node.output()
    summary = re.search(r"clidd-extractor: stopped; counted received (\d+), processed (\d+), "
                        r"lost_in_transport (\d+), malformed 0, dropped (\d+), failed 0",
                        output)
    assert summary, output
    received, processed, lost, dropped = map(int, summary.groups())
    assert processed == 0 and received == dropped >= 1
    assert "<- chosen" not in output
    assert "Traceback" not in output and "context is invalid" not in output, output


HANGING_TEARDOWN = """
import sys, threading
import rclpy.node
from clidd_ros.nodes.body import NodeBody
from clidd_ros.nodes.vo_node import main

real_destroy = rclpy.node.Node.destroy_node


def destroy_node(self):  # the node's own teardown never returns (the start-up probe's does)
    if isinstance(self, NodeBody):
        threading.Event().wait()
    return real_destroy(self)


rclpy.node.Node.destroy_node = destroy_node
sys.exit(main())
"""


def test_a_teardown_that_hangs_ends_in_a_bounded_hard_exit(tmp_path, ros_domain_id):
    """DDS that never finishes tearing down (Fast DDS once spun in destroy_participant for
    10+ minutes, ignoring signals; simulated by a destroy_node that never returns): after the
    exit line the node waits EXIT_GRACE_S, says so, and exits with its status."""
    script = tmp_path / "hanging_vo.py"
    script.write_text(HANGING_TEARDOWN)
    log = tmp_path / "vo.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, str(script), "--ros-args"], stdout=out,
                                stderr=subprocess.STDOUT, env=os.environ.copy())
        try:
            deadline = time.monotonic() + 120
            while "GIL switch interval" not in log.read_text():  # logged once it spins
                assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.1)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(60) == 0, log.read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    output = log.read_text()
    assert "clidd-vo: stopped; counted received 0" in output, output
    assert "clidd-vo: DDS did not shut down within 5 s; exiting anyway" in output, output
