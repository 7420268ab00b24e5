"""Every test runs with DDS on loopback and in a ROS domain of its own."""
import os
import random
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MUJOCO_GL', 'egl')

# Domains drawn per test from a per-run shuffled range, so parallel runs rarely meet and
# tests of one run never do.
_domains = list(range(1, 102))
random.Random(os.getpid()).shuffle(_domains)


@pytest.fixture(autouse=True)
def ros_domain(monkeypatch):
    domain = _domains.pop()
    _domains.insert(0, domain)
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    return domain
