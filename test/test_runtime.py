"""clidd_ros.runtime: the process-wide allocator, OpenMP and GIL settings of nodes and tools."""
from __future__ import annotations

import platform
import subprocess
import sys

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
