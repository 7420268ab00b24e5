"""Stale Fast DDS shared-memory ports: those of killed nodes go, a live node's stay."""
import fcntl
import os
import re
import signal
import subprocess
import sys
import time

from sim_bridge.dds_shm import SHM_DIR, port_domain, remove_stale_ports

LISTENER = """
import time
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node('shm_listener')
node.create_subscription(String, 'chatter', lambda msg: None, 10)
print('up', flush=True)
time.sleep(120)
"""


def _port_files(domain, shm_dir=SHM_DIR):
    ports = ((name, re.search(r'fastrtps_port(\d+)', name)) for name in os.listdir(shm_dir))
    return sorted(name for name, port in ports if port and port_domain(int(port[1])) == domain)


def _touch(path, data=b'x'):
    path.write_bytes(data)
    return path


def test_port_numbers_map_to_their_domain():
    assert port_domain(7411) == 0
    assert port_domain(7400 + 250 * 12 + 11) == 12
    assert port_domain(7400 + 250 * 12 + 249) == 12
    assert port_domain(7399) is None


def test_only_unowned_ports_of_the_domain_and_dead_segments_are_removed(tmp_path):
    stale = 7400 + 250 * 5 + 11           # killed reader: lock file left, nobody holds it
    closed = stale + 2                     # normally closed reader: no lock file at all
    live = stale + 4                       # lock held (below, by this process)
    other_domain = 7400 + 250 * 6 + 11     # stale, but not the domain asked for
    for port in (stale, closed, live, other_domain):
        _touch(tmp_path / f'fastrtps_port{port}')
        _touch(tmp_path / f'sem.fastrtps_port{port}_mutex')
    for port in (stale, live, other_domain):
        _touch(tmp_path / f'fastrtps_port{port}_el')
    _touch(tmp_path / 'fastrtps_0123456789abcdef')
    _touch(tmp_path / 'fastrtps_0123456789abcdef_el')
    _touch(tmp_path / 'fastrtps_fedcba9876543210')
    live_segment_lock = _touch(tmp_path / 'fastrtps_fedcba9876543210_el')
    _touch(tmp_path / 'unrelated_file')

    holders = [open(tmp_path / f'fastrtps_port{live}_el', 'rb'), open(live_segment_lock, 'rb')]
    try:
        for holder in holders:
            fcntl.flock(holder, fcntl.LOCK_EX)
        removed = remove_stale_ports(5, shm_dir=tmp_path)
    finally:
        for holder in holders:
            holder.close()

    assert sorted(removed) == sorted([
        f'fastrtps_port{stale}', f'fastrtps_port{stale}_el', f'sem.fastrtps_port{stale}_mutex',
        f'fastrtps_port{closed}', f'sem.fastrtps_port{closed}_mutex',
        'fastrtps_0123456789abcdef', 'fastrtps_0123456789abcdef_el'])
    left = set(os.listdir(tmp_path))
    assert {f'fastrtps_port{live}', f'fastrtps_port{live}_el', f'sem.fastrtps_port{live}_mutex',
            f'fastrtps_port{other_domain}', 'fastrtps_fedcba9876543210',
            'unrelated_file'} <= left
    assert not (tmp_path / f'fastrtps_port{closed}_el').exists()  # the check made no lock file


def test_a_missing_shm_directory_is_nothing_to_clean(tmp_path):
    assert remove_stale_ports(5, shm_dir=tmp_path / 'absent') == []


def test_a_real_nodes_port_is_kept_while_it_lives_and_removed_once_it_is_killed(ros_domain):
    node = subprocess.Popen([sys.executable, '-c', LISTENER], stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ))
    try:
        assert node.stdout.readline().strip() == 'up'
        deadline = time.monotonic() + 20
        while not _port_files(ros_domain) and time.monotonic() < deadline:
            time.sleep(0.1)
        ports = _port_files(ros_domain)
        assert any(name.endswith('_el') for name in ports), ports

        assert not any(name in ports for name in remove_stale_ports(ros_domain))
        assert _port_files(ros_domain) == ports
    finally:
        node.send_signal(signal.SIGKILL)
        node.wait(timeout=10)
        node.stdout.close()

    assert set(_port_files(ros_domain)) == set(ports)  # SIGKILL leaves them all behind
    removed = remove_stale_ports(ros_domain)
    assert set(ports) <= set(removed)
    assert _port_files(ros_domain) == []
