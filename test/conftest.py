"""Test isolation for DDS: loopback only, a fresh ROS domain per test, fast discovery."""
from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Set before rclpy creates any participant. Nothing leaves loopback.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
_profile = str(ROOT / "config" / "fastdds_fast_discovery.xml")
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = _profile  # Fast DDS 2.x
os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = _profile  # Fast DDS 3.x

# Domains 1..100 (safe port range); offset by pid so parallel pytest runs do not collide.
_domains = itertools.count(os.getpid() % 100)


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    domain = 1 + next(_domains) % 100
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    return domain


@pytest.fixture
def ros(ros_domain):
    from ros_harness import RosHarness

    harness = RosHarness(ros_domain)
    yield harness
    harness.shutdown()
