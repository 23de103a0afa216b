"""`clidd-bench transport`: a camera process publishing rgb8 images with Fast DDS's defaults
or with clidd_ros/fastdds.xml, counted by a subscriber in the benchmark's process."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from clidd_ros import runtime

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(not runtime.shm_has_room(), reason="/dev/shm too small for the profile")
def test_transport_counts_what_each_camera_setting_delivers(tmp_path, ros_domain_id):
    run = subprocess.run(
        [sys.executable, "-m", "clidd_ros.tools.bench_cli", "transport", "--sizes",
         "320x240,640x480", "--rate", "10", "--seconds", "2", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300, cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert run.returncode == 0, run.stdout + run.stderr
    report = json.loads((tmp_path / "transport.json").read_text())
    rows = {(r["size"], r["publisher_profile"]): r for r in report["results"]}
    assert sorted(rows) == [("320x240", "clidd"), ("320x240", "default"),
                            ("640x480", "clidd"), ("640x480", "default")]
    for row in rows.values():
        assert row["published"] == 20 and 0 <= row["received"] <= 20, row
        assert row["delivered_percent"] == pytest.approx(5.0 * row["received"])
    assert rows[("640x480", "default")]["image_kib"] == 900
    # what clidd_ros/fastdds.xml is for: a VGA colour camera reaches the subscriber
    assert rows[("640x480", "clidd")]["received"] >= 18, rows
    assert rows[("320x240", "default")]["received"] >= 18, rows  # under 512 KiB: no loss
    assert any(line.startswith("subscriber (this process): Fast DDS: 8 MiB")
               for line in report["header"]), report["header"]
    text = (tmp_path / "transport.md").read_text()
    assert "| 640x480 | 900 | default | 20 |" in text


def test_transport_refuses_an_unknown_profile():
    run = subprocess.run([sys.executable, "-m", "clidd_ros.tools.bench_cli", "transport",
                          "--profiles", "cyclone"], capture_output=True, text=True, timeout=120,
                         cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert run.returncode == 2
    assert run.stderr.strip().endswith("--profiles: cyclone; choose among default, clidd"), \
        run.stderr
