"""`clidd-bag process --vo`: the offline twin of the vo node writes T/odom into the output."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bag_helpers import BAGS, read_topic, stamp_ns

from clidd_ros.model.weights import load_manifest
from clidd_ros.vo import odometry_records

CLI = Path(sys.executable).parent / "clidd-bag"
TOPIC = "/camera/image_mono"


def test_process_vo_writes_odometry_that_equals_the_vo_core(tmp_path):
    if "A48" not in load_manifest()["variants"]:
        pytest.skip("no shipped A48 weights: random descriptors give no usable VO steps")
    out = tmp_path / "room_vo"
    run = subprocess.run([str(CLI), "process", str(BAGS / "textured_room"), str(out),
                          "--topic", TOPIC, "--vo", "--no-progress"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    matches = read_topic(out, f"{TOPIC}/matches")
    odometry = read_topic(out, f"{TOPIC}/odom")
    camera_info = read_topic(out, "/camera/camera_info")[0][1]
    expected = [r for r in odometry_records((m, camera_info) for _, m in matches) if r.step.ok]
    assert len(odometry) == len(expected) >= len(matches) - 2
    assert f"{len(odometry)} odometry messages" in run.stdout
    for (_, msg), record in zip(odometry, expected):
        assert msg.header.frame_id == "odom"
        assert msg.child_frame_id == "camera_optical"
        assert stamp_ns(msg.header) == record.stamp[0] * 1_000_000_000 + record.stamp[1]
        position = msg.pose.pose.position
        np.testing.assert_allclose([position.x, position.y, position.z], record.pose[:3, 3],
                                   atol=1e-9)
