"""clidd_ros.runtime: the process-wide allocator, OpenMP, GIL and Fast DDS settings."""
from __future__ import annotations

import fcntl
import os
import platform
import subprocess
import sys
import time

import pytest

from clidd_ros import runtime

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Whether a 40 MiB block (above glibc's largest dynamic mmap threshold, 32 MiB) gets its own
# mmap, before and after tune_allocator: mallinfo2().hblks counts the mmapped blocks.
PROBE = """
import ctypes, ctypes.util
from clidd_ros.runtime import tune_allocator
libc = ctypes.CDLL(ctypes.util.find_library("c"))
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
def mmapped(size=40 << 20):
    before = libc.mallinfo2().hblks
    block = libc.malloc(size)
    grew = libc.mallinfo2().hblks - before
    libc.free(block)
    return grew
print(mmapped(), tune_allocator(), mmapped(), sep="|")
"""


@pytest.fixture
def fresh(monkeypatch):
    """Forget what this process already applied, so each test sees a first call."""
    monkeypatch.setattr(runtime, "_applied", None)


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_tune_allocator_keeps_large_maps_in_the_heap():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         check=True).stdout.strip()
    before, text, after = out.split("|")
    assert text.startswith("glibc malloc: mmap threshold 64 MiB, trim threshold 256 MiB"), out
    assert (before, after) == ("1", "0"), out


def test_tune_allocator_applies_once_and_reports(fresh):
    assert runtime.allocator_setting().startswith("allocator defaults")
    text = runtime.tune_allocator()
    assert runtime.tune_allocator() is text
    assert runtime.allocator_setting() == text


def test_tuning_can_be_turned_off(fresh, monkeypatch):
    monkeypatch.setenv(runtime.DISABLE_ENV, "0")
    assert runtime.tune_allocator() == "glibc malloc defaults (CLIDD_MALLOC_TUNING=0)"


def _python(code: str, **env) -> str:
    import os

    environment = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, env={**environment, **env}).stdout.strip()


def test_node_processes_set_the_openmp_spin_count_before_torch_loads():
    """Importing a node module (what `ros2 run` does first) sets GOMP_SPINCOUNT, and does
    so before torch is imported: libgomp reads it only then."""
    out = _python("import os, sys\n"
                  "import clidd_ros.nodes\n"
                  "print('torch' in sys.modules, os.environ['GOMP_SPINCOUNT'])\n"
                  "import clidd_ros.nodes.extractor_node\n"
                  "print('torch' in sys.modules)")
    assert out.splitlines() == ["False 10000", "True"], out


def test_openmp_spin_count_of_the_user_wins_and_torch_first_is_reported():
    assert _python("from clidd_ros.runtime import configure_openmp; print(configure_openmp())",
                   GOMP_SPINCOUNT="5") == "OpenMP: GOMP_SPINCOUNT=5"
    out = _python("import torch\nfrom clidd_ros.runtime import configure_openmp\n"
                  "print(configure_openmp())")
    assert out.startswith("OpenMP settings as torch loaded them"), out


def test_node_processes_shorten_the_gil_switch_interval():
    """What run_node applies: the worker thread gets the GIL back within 0.5 ms."""
    out = _python("import sys\n"
                  "from clidd_ros.runtime import shorten_gil_switch_interval\n"
                  "before = sys.getswitchinterval()\n"
                  "print(before, shorten_gil_switch_interval(), sys.getswitchinterval())")
    assert out == "0.005 GIL switch interval 0.5 ms 0.0005", out


def test_the_fastdds_profile_is_the_default_transports_with_a_large_segment():
    """What the profile changes: Fast DDS's own transports (shared memory, UDPv4) for every
    participant of the process, the shared-memory segment 16x its 512 KiB default and
    4 MiB UDP socket buffers."""
    import xml.etree.ElementTree as ET

    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(runtime.FASTDDS_PROFILE).getroot()
    kinds = {d.find("f:transport_id", ns).text: d.find("f:type", ns).text
             for d in root.iterfind("f:transport_descriptors/f:transport_descriptor", ns)}
    assert sorted(kinds.values()) == ["SHM", "UDPv4"]
    segment = root.find("f:transport_descriptors/f:transport_descriptor[f:type='SHM']"
                        "/f:segment_size", ns)
    assert int(segment.text) == runtime.FASTDDS_SEGMENT_BYTES == 16 * (512 << 10)
    udp = root.find("f:transport_descriptors/f:transport_descriptor[f:type='UDPv4']", ns)
    assert int(udp.find("f:receiveBufferSize", ns).text) == 4 << 20  # capped by rmem_max
    participant = root.find("f:participant", ns)
    assert participant.get("is_default_profile") == "true"
    used = [t.text for t in participant.iterfind("f:rtps/f:userTransports/f:transport_id", ns)]
    assert sorted(used) == sorted(kinds)
    assert participant.find("f:rtps/f:useBuiltinTransports", ns).text == "false"


@pytest.mark.parametrize("environ, applied, says", [
    ({}, True, "Fast DDS: 8 MiB shared-memory segment"),
    ({"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}, True, "Fast DDS: 8 MiB"),
    ({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}, False,
     "rmw_cyclonedds_cpp: its own DDS settings"),
    ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}, False,
     "Fast DDS profile /etc/mine.xml (FASTRTPS_DEFAULT_PROFILES_FILE)"),
    ({"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}, False,
     "Fast DDS profile /etc/mine.xml (FASTDDS_DEFAULT_PROFILES_FILE)"),
    ({"CLIDD_FASTDDS_PROFILE": "0"}, False, "Fast DDS defaults (CLIDD_FASTDDS_PROFILE=0)"),
])
def test_configure_fastdds_sets_the_profile_unless_the_user_chose(environ, applied, says,
                                                                   monkeypatch):
    monkeypatch.setattr(runtime, "_fastdds_applied", None)
    monkeypatch.setattr(runtime, "_shm_free_bytes", lambda: 1 << 30)
    monkeypatch.setattr(runtime, "remove_dead_segments", lambda: (0, 0))
    given = dict(environ)
    assert runtime.configure_fastdds(given).startswith(says)
    assert runtime.fastdds_setting().startswith(says)
    if applied:
        assert given == {**environ, "FASTRTPS_DEFAULT_PROFILES_FILE": str(runtime.FASTDDS_PROFILE)}
        again = dict(given)  # a child process: the file inherited is ours, said the same way
        assert runtime.configure_fastdds(again).startswith(says) and again == given
    else:
        assert given == environ


def test_turned_off_in_a_child_of_a_process_that_set_it(monkeypatch):
    monkeypatch.setattr(runtime, "_fastdds_applied", None)
    given = {"FASTRTPS_DEFAULT_PROFILES_FILE": str(runtime.FASTDDS_PROFILE),
             "CLIDD_FASTDDS_PROFILE": "0"}
    assert runtime.configure_fastdds(given) == "Fast DDS defaults (CLIDD_FASTDDS_PROFILE=0)"
    assert given == {"CLIDD_FASTDDS_PROFILE": "0"}


def test_a_small_dev_shm_keeps_fastdds_defaults(monkeypatch):
    """A container's 64 MiB /dev/shm: a process whose segment does not fit ends with SIGBUS,
    so Fast DDS keeps its 512 KiB segments and the line says how to make room."""
    monkeypatch.setattr(runtime, "_fastdds_applied", None)
    monkeypatch.setattr(runtime, "_shm_free_bytes", lambda: 40 << 20)
    monkeypatch.setattr(runtime, "remove_dead_segments", lambda: (0, 0))
    given = {}
    assert runtime.configure_fastdds(given) == (
        "Fast DDS defaults (512 KiB segments): /dev/shm has 40 MiB free, too little for 8 MiB "
        "ones (a container's default: docker run --shm-size=256m); images over 512 KiB are "
        "mostly lost")
    assert given == {}


def _segment(folder, name: str, age_s: float, size: int = 4096):
    """A Fast DDS segment file and its lock file, ``age_s`` seconds old."""
    segment, lock = folder / name, folder / f"{name}_el"
    segment.write_bytes(b"\0" * size)
    lock.touch()
    then = time.time() - age_s
    os.utime(lock, (then, then))
    return segment, lock


def test_dead_segments_are_removed_live_young_and_port_ones_kept(tmp_path):
    dead = _segment(tmp_path, "fastrtps_00112233aabbccdd", 60, size=3 << 20)
    young = _segment(tmp_path, "fastrtps_0123456789abcdef", 1)  # its owner may lock it yet
    live = _segment(tmp_path, "fastrtps_fedcba9876543210", 60)
    port = _segment(tmp_path, "fastrtps_port7411", 60)  # shared by every live participant
    held = os.open(live[1], os.O_RDONLY)
    fcntl.flock(held, fcntl.LOCK_EX)  # as the living owner does
    try:
        assert runtime.remove_dead_segments(tmp_path) == (1, 3 << 20)
    finally:
        os.close(held)
    assert not any(path.exists() for path in dead)
    assert all(path.exists() for path in (*young, *live, *port))


def test_configure_fastdds_says_what_it_removed(monkeypatch):
    monkeypatch.setattr(runtime, "_fastdds_applied", None)
    monkeypatch.setattr(runtime, "_shm_free_bytes", lambda: 1 << 30)
    monkeypatch.setattr(runtime, "remove_dead_segments", lambda: (3, 24 << 20))
    assert runtime.configure_fastdds({}).endswith(
        "; removed 3 shared-memory segments (24 MiB) of Fast DDS processes that were killed")


@pytest.mark.skipif(not runtime.shm_has_room(), reason="/dev/shm too small for the profile")
def test_the_segment_of_a_killed_node_process_is_removed_a_living_ones_kept():
    """Real Fast DDS participants: the one killed with SIGKILL leaves its 8 MiB segment, the
    next start removes it, the living one's stays."""
    def start() -> tuple[subprocess.Popen, set[str]]:
        before = set(os.listdir(runtime.SHM_FOLDER))
        child = subprocess.Popen(
            [sys.executable, "-c", "import clidd_ros.nodes, rclpy, sys, time\n"
             "rclpy.init(); node = rclpy.create_node('segment_probe')\n"
             "print('up', flush=True); time.sleep(60)"],
            stdout=subprocess.PIPE, text=True, env={**os.environ, "ROS_DOMAIN_ID": "171"})
        assert child.stdout.readline().strip() == "up"
        made = {name for name in set(os.listdir(runtime.SHM_FOLDER)) - before
                if runtime.FASTDDS_SEGMENT_NAME.fullmatch(name)}
        assert len(made) == 1, made
        return child, made

    killed, killed_segment = start()
    living, living_segment = start()
    try:
        killed.kill()
        killed.wait()
        assert killed_segment <= set(os.listdir(runtime.SHM_FOLDER)), "Fast DDS removed it"
        segments, freed = runtime.remove_dead_segments(min_age_s=0)
        assert segments >= 1 and freed >= runtime.FASTDDS_SEGMENT_BYTES
        left = set(os.listdir(runtime.SHM_FOLDER))
        assert not killed_segment & left and living_segment <= left
    finally:
        living.kill()
        living.wait()
    runtime.remove_dead_segments(min_age_s=0)


@pytest.mark.skipif(not runtime.shm_has_room(), reason="/dev/shm too small for the profile")
def test_node_and_bag_processes_set_the_fastdds_profile_before_rclpy():
    """Importing the nodes or the rclpy side of the bag tools sets it (Fast DDS reads it
    when the process makes its first participant), and the file is there."""
    for module in ("clidd_ros.nodes", "clidd_ros.rosio"):
        out = _python("import os, sys\n"
                      f"import {module}\n"
                      "print('rclpy' in sys.modules, "
                      "os.path.isfile(os.environ['FASTRTPS_DEFAULT_PROFILES_FILE']))",
                      FASTRTPS_DEFAULT_PROFILES_FILE="", FASTDDS_DEFAULT_PROFILES_FILE="",
                      CLIDD_FASTDDS_PROFILE="1")
        assert out == "False True", (module, out)


def test_the_hint_for_lost_messages_names_the_segment_only_for_large_ones():
    large = runtime.lost_messages_hint(640 * 480 * 3, {})
    assert large.startswith("messages of 900 KiB do not fit the 512 KiB shared-memory segment")
    assert f"FASTRTPS_DEFAULT_PROFILES_FILE={runtime.FASTDDS_PROFILE}; " in large
    # A publisher that has the file loses none of them: then the node was too busy to take them.
    assert large.endswith("if it has that file, they were overwritten before they were taken "
                          "(a busy CPU: the nodes' qos_depth)")
    huge = runtime.lost_messages_hint(3840 * 2160 * 3, {})
    assert huge.startswith("messages of 23 MiB do not fit a Fast DDS publisher's shared-memory "
                           "segment (512 KiB by default, 8 MiB in clidd_ros/fastdds.xml)"), huge
    small = runtime.lost_messages_hint(320 * 240, {})
    assert small.startswith("DDS overwrote them before they were taken")
    assert runtime.lost_messages_hint(640 * 480 * 3, {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
                                      ) == small


def test_an_rmw_that_is_not_installed_is_named_before_rcl_ends_the_process(tmp_path):
    """rcl ends a process whose RMW_IMPLEMENTATION it cannot load at `import rclpy` (exit
    102, its own log line); the nodes and the bag tools say it in one line first."""
    problem = runtime.rmw_problem({"RMW_IMPLEMENTATION": "rmw_nosuch_cpp"})
    assert problem.startswith("RMW_IMPLEMENTATION=rmw_nosuch_cpp is not installed in this "
                              "environment (installed: "), problem
    assert "rmw_fastrtps_cpp" in problem and "shared" not in problem
    assert runtime.rmw_problem({"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}) is None
    assert runtime.rmw_problem({}) is None
    (tmp_path / "librmw_nosuch_cpp.so").touch()  # a full ROS install: on LD_LIBRARY_PATH
    assert runtime.rmw_problem({"RMW_IMPLEMENTATION": "rmw_nosuch_cpp",
                                "LD_LIBRARY_PATH": str(tmp_path)}) is None
    assert runtime.rmw_problem({"RMW_IMPLEMENTATION": "rmw_nosuch_cpp",
                                "AMENT_PREFIX_PATH": str(tmp_path.parent / "x")}) is not None

    import os

    env = {**os.environ, "RMW_IMPLEMENTATION": "rmw_nosuch_cpp"}
    repo = runtime.FASTDDS_PROFILE.parents[1]
    for command, prog in (("clidd_ros.nodes.extractor_node", "clidd-extractor: cannot start"),
                          ("clidd_ros.tools.bag_cli play bags/planar_flight",
                           "clidd-bag play: error")):
        run = subprocess.run([sys.executable, "-m", *command.split()], capture_output=True,
                             text=True, env=env, timeout=120, cwd=repo)
        assert run.returncode == 2, run.stderr
        assert run.stderr.strip().splitlines() == [f"{prog}: {problem}"], run.stderr


def test_a_domain_fast_dds_has_no_ports_for_is_named_before_it_ends_the_process(ros_domain_id):
    """Fast DDS ends a process at its first node when ROS_DOMAIN_ID is above 232 (exit 1, a
    log line about port numbers); the nodes say it in one line, exit 2. The limit is Fast
    DDS's own: 232 starts a node, 233 ends the process."""
    import os

    assert runtime.rmw_problem({"ROS_DOMAIN_ID": str(runtime.FASTDDS_MAX_DOMAIN_ID)}) is None
    other_rmw = runtime.rmw_problem({"ROS_DOMAIN_ID": "233",
                                     "RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"})
    assert "ROS_DOMAIN_ID" not in (other_rmw or "")  # its ports are its own business
    node = ("import rclpy; rclpy.init(); rclpy.create_node('probe'); "
            "print('started', flush=True); rclpy.shutdown()")
    for domain, started in ((runtime.FASTDDS_MAX_DOMAIN_ID, True),
                            (runtime.FASTDDS_MAX_DOMAIN_ID + 1, False)):
        env = {**os.environ, "ROS_DOMAIN_ID": str(domain)}
        run = subprocess.run([sys.executable, "-c", node], capture_output=True, text=True,
                             env=env, timeout=120)
        assert ("started" in run.stdout) == started, (domain, run.stdout, run.stderr)
    problem = runtime.rmw_problem({"ROS_DOMAIN_ID": "233"})
    assert problem.startswith("ROS_DOMAIN_ID=233 is above 232, the last domain Fast DDS has "
                              "port numbers for"), problem
    env = {**os.environ, "ROS_DOMAIN_ID": "233"}
    run = subprocess.run([sys.executable, "-m", "clidd_ros.nodes.extractor_node"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().splitlines() == [f"clidd-extractor: cannot start: {problem}"]
