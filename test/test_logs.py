"""
Children's logs roll: bounded on disk whatever a node writes, the newest lines always kept.

``RollingLog`` alone (sizes, file count, order, a full disk), ``OutputPump`` with a real child
process writing far past the bound, and a real policy_node started the way ``dnce demo`` and
``dnce learn`` start it, made to log past a small bound over DDS.
"""
import errno
import subprocess
import sys
import time

import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from dnce_ros.cli.main import build_parser
from dnce_ros.cli.common import log_bounds
from dnce_ros.orchestration.logs import (LOG_BACKUPS, LOG_MAX_BYTES, OutputPump, RollingLog,
                                         log_files, read_log)
from dnce_ros.orchestration.processes import (NodeProcess, ProcessGroup, ros_environment,
                                              wait_until)
from sim_bridge import wire


def _files(path):
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(path.name))


def test_a_log_rolls_before_it_passes_its_bound_and_keeps_the_newest_lines(tmp_path):
    path = tmp_path / 'node.log'
    log = RollingLog(path, max_bytes=1000, backups=2)
    lines = [f'line {i:05d} {"x" * 40}\n'.encode() for i in range(1000)]  # 51 kB, 51 x bound
    for line in lines:
        log.write(line)
    log.close()
    assert _files(path) == ['node.log', 'node.log.1', 'node.log.2']  # 2 backups, no more
    assert all(p.stat().st_size <= 1000 for p in log_files(path))
    assert log.rolls >= 50 and log.dropped_lines == 0
    # Whole lines only, oldest file first, nothing missing between the files kept, and the
    # very last line written at the end of the current file.
    kept = read_log(path).encode().splitlines(keepends=True)
    assert kept == lines[-len(kept):] and len(kept) >= 2 * 1000 // len(lines[0])
    assert path.read_bytes().endswith(lines[-1])


def test_no_backups_keeps_one_file_and_a_line_longer_than_the_bound_keeps_its_end(tmp_path):
    path = tmp_path / 'node.log'
    log = RollingLog(path, max_bytes=100, backups=0)
    log.write(b'first\n')
    log.write(b'a' * 500 + b'END\n')
    log.close()
    assert _files(path) == ['node.log']
    assert path.stat().st_size == 100 and path.read_bytes().endswith(b'END\n')
    with pytest.raises(ValueError):
        RollingLog(tmp_path / 'bad.log', max_bytes=0)


def test_a_full_disk_drops_lines_and_writing_resumes_when_it_can(tmp_path, monkeypatch):
    path = tmp_path / 'node.log'
    log = RollingLog(path, max_bytes=10_000, backups=1)
    log.write(b'before\n')

    class Full:
        def write(self, data):
            raise OSError(errno.ENOSPC, 'No space left on device')

        def close(self):
            pass
    log._file = Full()
    log.write(b'lost\n')
    assert log.dropped_lines == 1
    log.write(b'after\n')  # the file is opened again (appending)
    log.close()
    assert path.read_bytes() == b'before\nafter\n'


def test_a_child_writing_far_past_the_bound_never_blocks_and_its_log_stays_bounded(tmp_path):
    """100 000 lines (~1.3 MB) through a pipe into a 20 kB log with 3 backups."""
    path = tmp_path / 'child.log'
    child = subprocess.Popen([sys.executable, '-c', 'import sys\nfor i in range(100000): '
                              'print(f"line {i} of the child", file=sys.stderr)'],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    log = RollingLog(path, max_bytes=20_000, backups=3)
    pump = OutputPump(child.stdout, log)
    assert child.wait(120) == 0  # it was never held up by its own output
    pump.join(30)
    assert not pump.thread.is_alive()
    assert _files(path) == ['child.log', 'child.log.1', 'child.log.2', 'child.log.3']
    assert sum(p.stat().st_size for p in log_files(path)) <= 4 * 20_000
    kept = read_log(path).splitlines()
    assert kept[-1] == 'line 99999 of the child'
    first = int(kept[0].split()[1])  # consecutive from the oldest line kept to the newest
    assert kept == [f'line {i} of the child' for i in range(first, 100000)]


def test_the_tail_of_a_log_rolling_under_the_reader_is_read_whole(tmp_path):
    """``log_tail`` (the lines quoted when a child dies) while the pump rolls every few lines."""
    child = NodeProcess.__new__(NodeProcess)  # its log plumbing, around a plain child
    child.log_path = tmp_path / 'child.log'
    child.log = RollingLog(child.log_path, max_bytes=400, backups=2)
    child.proc = subprocess.Popen([sys.executable, '-c', 'for i in range(50000): '
                                   'print(f"line {i} of the child", flush=i % 50 == 0)'],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    child._pump = OutputPump(child.proc.stdout, child.log)
    tails = 0
    while child.alive():
        tail = child.log_tail(3).splitlines()
        assert all(line.startswith('line ') for line in tail), tail
        tails += 1
    child._pump.join(30)
    assert child.log.rolls > 100 and tails > 10
    assert child.log_tail(1) == 'line 49999 of the child'


def test_the_log_bounds_are_options_of_demo_and_learn():
    parser = build_parser()
    args = parser.parse_args(['learn', '--log-max-mb', '0.5', '--log-backups', '1'])
    assert log_bounds(args) == {'log_max_bytes': 2**19, 'log_backups': 1}
    args = parser.parse_args(['demo'])
    assert log_bounds(args) == {'log_max_bytes': LOG_MAX_BYTES, 'log_backups': LOG_BACKUPS}
    for bad in (['--log-max-mb', '0'], ['--log-backups', '-1']):
        with pytest.raises(SystemExit):
            parser.parse_args(['learn', *bad])


@pytest.mark.dds
def test_a_running_node_logging_past_its_bound_rolls_and_ros_keeps_no_copy(tmp_path):
    """
    A policy_node (started as the orchestration starts nodes) is made to log past 400 bytes.

    Bad goals, bad observations and stop changes, each kind logged at most once a second:
    with a 400-byte bound and 2 backups its log rolls many times and keeps at most 3 files,
    each within the bound, the newest line in ``policy_node.log``. ROS's own per-process log
    file, which never rolls, is not written for it.
    """
    ros_log = tmp_path / 'ros_log'
    env = {**ros_environment(), 'ROS_LOG_DIR': str(ros_log)}  # the child's, not this test's
    rclpy.init()
    node = rclpy.create_node('log_probe')
    stop = node.create_publisher(Bool, 'stop', wire.GOAL_QOS)
    goal = node.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
    obs = node.create_publisher(JointState, 'observation', wire.CONTROL_QOS)
    bad_goals = [wire.pose_message([1.3, 0.75, 0.5], wire.time_from_seconds(0), frame='map'),
                 wire.pose_message([float('nan'), 0.75, 0.5], wire.time_from_seconds(0)),
                 wire.pose_message([9.0, 9.0, 9.0], wire.time_from_seconds(0))]
    logs = tmp_path / 'logs'
    try:
        with ProcessGroup(log_max_bytes=400, log_backups=2) as group:
            policy = group.start('policy_node', {'task': 'fetch_reach'}, env=env,
                                 log_dir=logs)
            wait_until(lambda: stop.get_subscription_count() >= 1
                       and goal.get_subscription_count() >= 1
                       and obs.get_subscription_count() >= 1, 90.0,
                       lambda s: rclpy.spin_once(node, timeout_sec=s), group, 'policy_node')
            sent = 0
            deadline = time.monotonic() + 60.0
            while policy.log.rolls < 5 and time.monotonic() < deadline:
                stop.publish(Bool(data=sent % 2 == 0))
                goal.publish(bad_goals[sent % 3])
                obs.publish(wire.vector_message([0.0] * 3, ['x'] * 3,
                                                wire.time_from_seconds(sent + 1)))
                sent += 1
                time.sleep(0.05)
                group.check()
            stop.publish(Bool(data=False))
            time.sleep(1.5)  # a kind of problem not seen for a second is logged at once
            goal.publish(wire.pose_message([1.3, 0.75, 0.5], wire.time_from_seconds(0),
                                           frame='marker_frame'))
            wait_until(lambda: 'marker_frame' in policy.log_tail(3), 30.0, group=group,
                       what='the newest line')
            group.check()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    path = logs / 'policy_node.log'
    assert policy.log.rolls >= 5, (sent, read_log(path)[-500:])
    assert _files(path) == ['policy_node.log', 'policy_node.log.1', 'policy_node.log.2']
    assert all(p.stat().st_size <= 400 for p in log_files(path))
    assert 'marker_frame' in path.read_text()
    assert not ros_log.exists() or not any(ros_log.iterdir()), list(ros_log.iterdir())
