"""Every test runs with DDS on loopback and in a ROS domain of its own."""
import os
import random
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from sim_bridge.dds_shm import remove_stale_ports  # noqa: E402

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MUJOCO_GL', 'egl')

# Domains drawn per test from a per-run shuffled range, so parallel runs rarely meet and
# tests of one run never do.
# DNCE_TEST_DOMAINS=LO-HI keeps a run inside its own range, for machines shared by several
# people running tests at once (the default range is what CI uses).
_low, _, _high = os.environ.get('DNCE_TEST_DOMAINS', '1-101').partition('-')
_domains = list(range(int(_low), int(_high or _low) + 1))
random.Random(os.getpid()).shuffle(_domains)


@pytest.fixture(autouse=True)
def ros_domain(monkeypatch):
    domain = _domains.pop()
    _domains.insert(0, domain)
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    # Earlier runs reuse these domains and SIGKILL nodes in them: their shared-memory ports
    # must not be reopened (sim_bridge.dds_shm).
    remove_stale_ports(domain)
    return domain


@pytest.fixture
def one_torch_thread():
    """Small networks on a busy 2-core machine: extra threads only add synchronisation."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
