"""Shared fixtures: a private ROS_DOMAIN_ID per test, paths to ../shared."""
from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

# backend auto on the CPU would time the engines on each new extractor's first frame; the
# suite tests the torch path under auto (the engines are tested by name, and auto's choice
# in test_backend_auto.py, which unpins it). Nodes started as subprocesses inherit this.
os.environ.setdefault("CLIDD_CPU_BACKEND", "torch")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

# Domain ids 1..100, offset by pid so two concurrent pytest runs rarely collide.
_domains = itertools.count((os.getpid() * 7) % 100)


def next_domain_id() -> int:
    return 1 + next(_domains) % 100


@pytest.fixture
def ros_domain_id(monkeypatch) -> int:
    """A ROS_DOMAIN_ID of this test's own, exported for subprocesses too."""
    domain = next_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("RMW_IMPLEMENTATION",
                       os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"))
    return domain


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is absent")
    return SHARED


@pytest.fixture
def ros(ros_domain_id):
    """test_nodes.Ros: a private rclpy context on this test's domain, closed after it."""
    from test_nodes import Ros

    harness = Ros(ros_domain_id)
    yield harness
    harness.close()


@pytest.fixture
def weights_folder(tmp_path, monkeypatch) -> Path:
    """An empty folder that stands in for clidd_ros/weights (and its manifest.json) for this
    test: a checkout without shipped weights until the test puts some there."""
    import clidd_ros.model.weights as weights

    folder = tmp_path / "weights"
    folder.mkdir()
    monkeypatch.setattr(weights, "WEIGHTS_DIR", folder)
    monkeypatch.setattr(weights, "MANIFEST", folder / "manifest.json")
    return folder
