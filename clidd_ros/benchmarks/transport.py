"""`clidd-bench transport`: how many camera images DDS delivers, by image size and by the
publisher's Fast DDS settings.

A camera driver stands in as a separate process (plain rclpy, best effort, keep last 1, as
drivers publish): it waits for our subscriber, then publishes ``--rate`` Hz of ``WxH`` images
for ``--seconds``, with Fast DDS's defaults (``default``) or with ``clidd_ros/fastdds.xml``
(``clidd``, what every clidd_ros process starts with). The subscriber, in this process (best
effort, keep last 1, as the extractor), counts what arrives. Fast DDS's default 512 KiB
shared-memory segment loses most images larger than itself; the table shows by how much.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

from ..report import markdown_table
from ..runtime import FASTDDS_PROFILE, FASTDDS_PROFILE_ENV, fastdds_setting
from .measure import parse_sizes, run_header, write_report

# The camera: publishes argv[2] images of argv[3]x argv[4] rgb8 at argv[5] Hz on argv[1], frame
# index in frame_id, once a subscriber is matched; prints how many it published.
CAMERA = """
import sys, time
import numpy as np, rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
topic, count, width, height, rate = sys.argv[1], *map(int, sys.argv[2:5]), float(sys.argv[5])
rclpy.init()
node = rclpy.create_node("clidd_bench_camera")
pub = node.create_publisher(Image, topic, qos_profile_sensor_data)
deadline = time.monotonic() + 60
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.1)
time.sleep(1.0)  # the subscriber makes its own end of the match a moment later
start = time.monotonic()
for index in range(count):
    msg = Image(height=height, width=width, encoding="rgb8", step=width * 3)
    msg.header.frame_id = str(index)
    msg.data = np.full(width * height * 3, index % 256, np.uint8).tobytes()
    pub.publish(msg)
    time.sleep(max(0.0, start + (index + 1) / rate - time.monotonic()))
print("published", count, flush=True)
"""
PROFILES = ("default", "clidd")


@dataclass
class Result:
    size: str
    image_kib: int
    publisher_profile: str
    published: int
    received: int

    @property
    def delivered_percent(self) -> float:
        return 100.0 * self.received / self.published if self.published else 0.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="640x480,1280x720,1920x1080",
                        help="WxH of the rgb8 images, comma-separated")
    parser.add_argument("--rate", type=float, default=30.0, help="images per second")
    parser.add_argument("--seconds", type=float, default=6.0, help="seconds per case")
    parser.add_argument("--profiles", default=",".join(PROFILES),
                        help="the camera's Fast DDS settings: default (Fast DDS's own), clidd "
                        "(clidd_ros/fastdds.xml); comma-separated")


def camera_env(profile: str) -> dict[str, str]:
    """The camera process's environment: Fast DDS's defaults, or this package's profile."""
    env = {key: value for key, value in os.environ.items() if key not in FASTDDS_PROFILE_ENV}
    if profile == "clidd":
        env[FASTDDS_PROFILE_ENV[0]] = str(FASTDDS_PROFILE)
    return env


def measure(width: int, height: int, profile: str, rate: float, seconds: float) -> Result:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    topic = f"/clidd_bench_transport_{uuid.uuid4().hex[:8]}"
    count = max(1, round(rate * seconds))
    context = rclpy.Context()
    rclpy.init(context=context)  # ROS_DOMAIN_ID from the environment
    try:
        node = rclpy.create_node("clidd_bench_transport", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        received = []
        node.create_subscription(Image, topic, lambda msg: received.append(msg.header.frame_id),
                                 qos_profile_sensor_data)
        camera = subprocess.Popen([sys.executable, "-c", CAMERA, topic, str(count), str(width),
                                   str(height), str(rate)], env=camera_env(profile),
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        deadline = time.monotonic() + seconds + 90
        while camera.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        ended = time.monotonic()
        while time.monotonic() - ended < 1.0:  # what is still on its way
            executor.spin_once(timeout_sec=0.05)
        if camera.poll() is None:
            camera.kill()
            raise RuntimeError(f"the camera process did not finish within {seconds + 90:.0f} s")
        published = int(camera.stdout.read().split()[-1])
    finally:
        rclpy.try_shutdown(context=context)
    return Result(f"{width}x{height}", width * height * 3 // 1024, profile, published,
                  len(received))


COLUMNS = [("image (rgb8)", "size", ""), ("KiB", "image_kib", "d"),
           ("camera's Fast DDS settings", "publisher_profile", ""),
           ("published", "published", "d"), ("received", "received", "d"),
           ("delivered %", "delivered_percent", ".0f")]


def _rows(results: list[Result]) -> list[dict]:
    return [{**asdict(r), "delivered_percent": r.delivered_percent} for r in results]


def run(args: argparse.Namespace) -> int:
    profiles = [p for p in args.profiles.split(",") if p]
    unknown = sorted(set(profiles) - set(PROFILES))
    if unknown or not profiles:
        raise ValueError(f"--profiles: {', '.join(unknown) or 'none given'}; choose among "
                         f"{', '.join(PROFILES)}")
    header = [*run_header(), f"subscriber (this process): {fastdds_setting()}"]
    results = []
    for height, width in parse_sizes(args.sizes):
        for profile in profiles:
            result = measure(width, height, profile, args.rate, args.seconds)
            print(f"{result.size} {result.publisher_profile}: {result.received} of "
                  f"{result.published} delivered", flush=True)
            results.append(result)
    table = markdown_table(_rows(results), COLUMNS)
    print(table)
    if args.out:
        out = Path(args.out)
        title = f"transport: rgb8 images at {args.rate:g} Hz for {args.seconds:g} s, best effort"
        write_report(out / "transport.md", title, header, [table])
        (out / "transport.json").write_text(json.dumps(
            {"header": header, "rate_hz": args.rate, "seconds": args.seconds,
             "results": _rows(results)}, indent=2) + "\n")
    return 0
