"""Process-wide settings for the long-running processes (nodes, `clidd-bench`, `clidd-bag`).

OpenMP: libgomp (torch's CPU threads) lets an idle worker thread spin up to GOMP_SPINCOUNT
(default 300,000) iterations before it sleeps. Spinning keeps the parallel regions of a
forward pass back to back, but it also spins through the Python between them and after the
frame, on a core that other processes of a small CPU need. Measured on the 2-core VM with
`clidd-bench soak` (extractor + matcher processes, 30 Hz): 300,000 gave 17-19 Hz out,
20,000 22 Hz, 10,000 26.5 Hz, 3,000 28.4 Hz, 100 29 Hz; A48 alone ran as fast at 10,000-20,000
as at 300,000, ~1.8x slower at 100, in between at 3,000 (docs/benchmarks.md). 10,000 is the default
here; set GOMP_SPINCOUNT yourself to move along that trade-off. libgomp reads it once, when
torch loads it, so :func:`configure_openmp` must run before torch is imported.

glibc's malloc serves every allocation above its mmap threshold (128 KiB, raised dynamically
up to 32 MiB) with a fresh mmap and gives it back with munmap, and it trims the heap top
as soon as 128 KiB are free. A CLIDD forward allocates and frees the same few-MiB feature
maps every frame, so by default each frame pays for new page mappings and their page
faults again. With the settings below the maps are reused from the heap: on the 2-core
development VM the extractor node's A48 time at 640x480 fell by about a fifth
(docs/benchmarks.md). Memory then stays mapped at the peak working set of one frame instead of
being returned between frames.

The GIL: a node's executor thread takes images while its worker thread runs the network,
which drops the GIL inside each torch op and takes it back between ops. When the executor
drains a burst (a deep reliable queue, a bag replayed fast) it keeps the GIL until Python's
switch interval (5 ms) forces it off, so every op of the frame in progress can wait up to 5 ms.
Measured with test_nodes.py's reliable burst of 100 images (2-core VM, three interleaved runs):
5 ms: Extractor p99 60-1350 ms during the burst; 0.5 ms: 56-99 ms.

Fast DDS: its default shared-memory segment (512 KiB per participant) loses most best-effort
images larger than itself, at any rate (640x480 rgb8: 12-36 of 240 arrived at 30 Hz, 6 of 40
at 5 Hz; `clidd-bag play` of such a bag: 4 and 17 of 20). :func:`configure_fastdds` points
Fast DDS at ``clidd_ros/fastdds.xml`` (the same transports, an 8 MiB segment) unless the
user chose a profile, or /dev/shm has too little room (each participant fills its whole
segment there at once: 32 MiB ones took 34 MB of RAM per process); Fast DDS reads it when
the process creates its first participant, so it runs before ``rclpy.init``. The
publisher's segment is what counts: a camera driver started without the file still loses
them, and the nodes say so (``lost_messages_hint``). A killed process leaves its segment in
/dev/shm (RAM) for good: 37 of them, 1.3 GB, after a test run that kills nodes on purpose.
:func:`remove_dead_segments` removes those whose owner is gone when a process starts.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import re
import sys
import time
from pathlib import Path

MMAP_THRESHOLD_BYTES = 64 << 20  # far above the 1-10 MiB maps of a 640x480 frame
TRIM_THRESHOLD_BYTES = 256 << 20
DISABLE_ENV = "CLIDD_MALLOC_TUNING"  # "0" keeps glibc's defaults

FASTDDS_PROFILE = Path(__file__).with_name("fastdds.xml")
FASTDDS_PROFILE_ENV = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FASTDDS_DISABLE_ENV = "CLIDD_FASTDDS_PROFILE"  # "0" keeps Fast DDS's defaults
FASTDDS_DEFAULT_SEGMENT_BYTES = 512 << 10
FASTDDS_SEGMENT_BYTES = 8 << 20  # the profile's; each process holds it in /dev/shm
SHM_FOLDER = Path("/dev/shm")
SHM_FREE_SEGMENTS = 16  # room for this many processes' segments, or Fast DDS's defaults
# A Fast DDS participant's segment is /dev/shm/fastrtps_<16 hex digits>, and its owner holds
# an flock on the file beside it with "_el" appended while it lives.
FASTDDS_SEGMENT_NAME = re.compile(r"fastrtps_[0-9a-f]{16}")
DEAD_SEGMENT_MIN_AGE_S = 10.0  # a starting process creates its lock file before it locks it
FASTDDS_RMWS = ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")

SPIN_COUNT = "10000"
GIL_SWITCH_INTERVAL_S = 0.0005
_M_TRIM_THRESHOLD = -1  # from glibc's <malloc.h>
_M_MMAP_THRESHOLD = -3

_applied: str | None = None
_fastdds_applied: str | None = None


def tune_allocator() -> str:
    """Apply the malloc settings above once per process; returns what was done, in words.

    A no-op (said so) off glibc or when ``CLIDD_MALLOC_TUNING=0``.
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def shorten_gil_switch_interval() -> str:
    """Let the worker thread take the GIL back sooner (see the module docstring)."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    return gil_setting()


def gil_setting() -> str:
    """For logs and benchmark reports: this process's switch interval."""
    return f"GIL switch interval {sys.getswitchinterval() * 1e3:g} ms"


def configure_openmp() -> str:
    """Default GOMP_SPINCOUNT (see the module docstring) unless the user set it; says what
    applies, or that torch was imported first and libgomp keeps what it read then."""
    if "torch" in sys.modules:
        return f"OpenMP settings as torch loaded them (GOMP_SPINCOUNT={_spin_count()})"
    os.environ.setdefault("GOMP_SPINCOUNT", SPIN_COUNT)
    return openmp_setting()


def configure_fastdds(environ=os.environ) -> str:
    """Fast DDS's profile file set to :data:`FASTDDS_PROFILE` unless the user chose one (or
    another RMW, or ``CLIDD_FASTDDS_PROFILE=0``); says what applies. Before ``rclpy.init``."""
    global _fastdds_applied
    other = _other_rmw(environ)
    chosen = next((name for name in FASTDDS_PROFILE_ENV if environ.get(name)), None)
    if other:
        _fastdds_applied = f"{other}: its own DDS settings"
    elif chosen and environ[chosen] != str(FASTDDS_PROFILE):  # ours only when inherited
        _fastdds_applied = f"Fast DDS profile {environ[chosen]} ({chosen})"
    elif environ.get(FASTDDS_DISABLE_ENV) == "0":
        environ.pop(FASTDDS_PROFILE_ENV[0], None)
        _fastdds_applied = f"Fast DDS defaults ({FASTDDS_DISABLE_ENV}=0)"
    else:
        segments, freed = remove_dead_segments()  # before the room left is measured
        if shm_has_room():
            environ[FASTDDS_PROFILE_ENV[0]] = str(FASTDDS_PROFILE)
            _fastdds_applied = (f"Fast DDS: 8 MiB shared-memory segment for large images "
                                f"({FASTDDS_PROFILE_ENV[0]}={FASTDDS_PROFILE}; "
                                f"{FASTDDS_DISABLE_ENV}=0 keeps Fast DDS's defaults)")
        else:  # a process that cannot place its segment there dies (SIGBUS)
            environ.pop(FASTDDS_PROFILE_ENV[0], None)
            _fastdds_applied = (
                f"Fast DDS defaults (512 KiB segments): {SHM_FOLDER} has "
                f"{_shm_free_bytes() >> 20} MiB free, too little for 8 MiB ones (a container's "
                "default: docker run --shm-size=256m); images over 512 KiB are mostly lost")
        if segments:
            _fastdds_applied += (f"; removed {segments} shared-memory segments ({freed >> 20} "
                                 f"MiB) of Fast DDS processes that were killed")
    return _fastdds_applied


def remove_dead_segments(folder: Path = SHM_FOLDER,
                         min_age_s: float = DEAD_SEGMENT_MIN_AGE_S) -> tuple[int, int]:
    """Removes the segments of Fast DDS participants that ended without closing (a killed
    process leaves its whole segment in RAM: 8 MiB each with the profile); returns how many
    and their bytes. A segment is dead when nobody holds the lock on its "_el" file, as
    Fast DDS's own ``fastdds shm clean`` decides; segments of other users stay."""
    import fcntl

    segments = freed = 0
    now = time.time()
    for lock in folder.glob("fastrtps_*_el"):
        segment = lock.with_name(lock.name[:-3])
        if not FASTDDS_SEGMENT_NAME.fullmatch(segment.name):
            continue  # the port files are shared by the live participants
        try:
            if now - lock.stat().st_mtime < min_age_s:
                continue
            fd = os.open(lock, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held while the owner lives
            size = segment.stat().st_size if segment.exists() else 0
            segment.unlink(missing_ok=True)
            lock.unlink()
            segments, freed = segments + 1, freed + size
        except OSError:  # alive, or not ours to remove
            pass
        finally:
            os.close(fd)
    return segments, freed


def shm_has_room() -> bool:
    """Whether /dev/shm has room for :data:`SHM_FREE_SEGMENTS` of the profile's segments."""
    return _shm_free_bytes() >= SHM_FREE_SEGMENTS * FASTDDS_SEGMENT_BYTES


def _shm_free_bytes() -> int:
    try:
        stat = os.statvfs(SHM_FOLDER)
    except OSError:  # no shared memory: Fast DDS uses UDP alone
        return 0
    return stat.f_bavail * stat.f_frsize


def fastdds_setting() -> str:
    """What :func:`configure_fastdds` did in this process (for the nodes' start-up line)."""
    return _fastdds_applied or "Fast DDS settings unchanged (configure_fastdds was not called)"


def _other_rmw(environ) -> str | None:
    """The RMW in use when it is not Fast DDS (rclpy's default on Jazzy when unset)."""
    rmw = environ.get("RMW_IMPLEMENTATION") or FASTDDS_RMWS[0]
    return None if rmw in FASTDDS_RMWS else rmw


# Fast DDS's ports are 7400 + 250 * domain + offsets: above this domain they pass 65535
FASTDDS_MAX_DOMAIN_ID = 232


def rmw_problem(environ=os.environ) -> str | None:
    """Why rclpy cannot start with this ``RMW_IMPLEMENTATION`` and ``ROS_DOMAIN_ID``, or
    None. rcl checks the RMW when rclpy is imported and ends the process there (exit 102, its
    own log line), so nodes and tools ask first: a library ``librmw_<name>.so`` must be in the
    lib folder rclpy was installed with (the PyPI wheels), on LD_LIBRARY_PATH or under
    AMENT_PREFIX_PATH. Fast DDS ends the process at the first node (exit 1, a log line about
    port numbers) when the domain is above FASTDDS_MAX_DOMAIN_ID."""
    import importlib.util

    domain = environ.get("ROS_DOMAIN_ID", "").strip()
    if not _other_rmw(environ) and domain.isdigit() and int(domain) > FASTDDS_MAX_DOMAIN_ID:
        return (f"ROS_DOMAIN_ID={domain} is above {FASTDDS_MAX_DOMAIN_ID}, the last domain "
                "Fast DDS has port numbers for (7400 + 250 × domain): use 0 … 101, the "
                "domains ROS advises on Linux")
    name = environ.get("RMW_IMPLEMENTATION")
    rclpy = importlib.util.find_spec("rclpy")
    if not name or rclpy is None or not rclpy.origin:  # no rclpy: its ImportError says it
        return None
    folders = [Path(rclpy.origin).parents[3],  # <prefix>/lib/pythonX.Y/site-packages/rclpy
               *(Path(p) for p in environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if p),
               *(Path(p) / "lib" for p in environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
                 if p)]
    if any((folder / f"lib{name}.so").exists() for folder in folders):
        return None
    found = sorted({path.name[3:-3] for folder in folders if folder.is_dir()
                    for path in folder.glob("librmw_*_cpp.so")
                    if not path.name.startswith(("librmw_dds_common", "librmw_fastrtps_shared"))})
    return (f"RMW_IMPLEMENTATION={name} is not installed in this environment (installed: "
            f"{', '.join(found) or 'none found'}): install it, or set RMW_IMPLEMENTATION to one "
            "of those")


def lost_messages_hint(message_bytes: int, environ=os.environ) -> str:
    """Why messages were lost before reaching a subscriber, and what to do, in one clause."""
    if _other_rmw(environ) or message_bytes <= FASTDDS_DEFAULT_SEGMENT_BYTES:
        return ("DDS overwrote them before they were taken (a subscription keeps as many as "
                "its QoS depth, the nodes' qos_depth): a busy CPU or a lossy network")
    if message_bytes > FASTDDS_SEGMENT_BYTES:
        return (f"messages of {message_bytes >> 20} MiB do not fit a Fast DDS publisher's "
                "shared-memory segment (512 KiB by default, 8 MiB in clidd_ros/fastdds.xml), "
                "which loses most of them: start the publisher with a copy of "
                f"{FASTDDS_PROFILE} whose segment_size is larger than them")
    return (f"messages of {message_bytes / 1024:.0f} KiB do not fit the 512 KiB shared-memory "
            "segment of a Fast DDS publisher with default settings, which loses most of them: "
            "start the publisher (the camera driver) with "
            f"{FASTDDS_PROFILE_ENV[0]}={FASTDDS_PROFILE}; if it has that file, they were "
            "overwritten before they were taken (a busy CPU: the nodes' qos_depth)")


def openmp_setting() -> str:
    """For benchmark reports: the spin count libgomp read (when nothing changed it since)."""
    return f"OpenMP: GOMP_SPINCOUNT={_spin_count()}"


def _spin_count() -> str:
    return os.environ.get("GOMP_SPINCOUNT", "libgomp default (300000)")


def allocator_setting() -> str:
    """What :func:`tune_allocator` did in this process (for benchmark reports)."""
    return _applied or "allocator defaults (tune_allocator was not called)"


def _apply() -> str:
    if os.environ.get(DISABLE_ENV, "1") == "0":
        return f"glibc malloc defaults ({DISABLE_ENV}=0)"
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return "allocator defaults (no glibc mallopt)"
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    if not (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
            and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)):
        return "glibc malloc defaults (mallopt refused the settings)"
    return (f"glibc malloc: mmap threshold {MMAP_THRESHOLD_BYTES >> 20} MiB, trim threshold "
            f"{TRIM_THRESHOLD_BYTES >> 20} MiB ({DISABLE_ENV}=0 turns this off)")
