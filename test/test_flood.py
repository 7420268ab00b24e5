"""
Goal floods: answers keep coming, the log stays bounded, memory does not run away.

``ProblemLog`` is tested alone (its kinds, counts and bounds); the short flood is a seeded,
seconds-long run of ``dnce bench flood`` that asserts behaviour only (no timing).
"""
import types

import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import serialize_message

from dnce_ros.bench.flood import run_flood_bench
from sim_bridge import wire
from sim_bridge.problem_log import ProblemLog, problem_kind


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_problem_kinds_squash_the_numbers_and_names_but_keep_the_problems_apart():
    a = problem_kind('goal rejected: goal position [1.2, nan, 0.5] is not finite')
    assert a == problem_kind('goal rejected: goal position [inf, 3, -2e-05] is not finite')
    frame = problem_kind("goal rejected: goal frame is 'map_12', expected 'world'")
    assert frame == problem_kind("goal rejected: goal frame is '', expected 'world'")
    assert len({a, frame, problem_kind('observation has 7 values, expected 10')}) == 3


def test_each_kind_is_logged_at_most_once_a_second_with_the_count_of_the_rest():
    lines, clock = [], Clock()
    log = ProblemLog(lines.append, period=1.0, clock=clock)
    for i in range(1000):
        clock.now = i * 0.001  # 1000 reports in one second
        log(f'goal rejected: goal position [{i}, nan, 0] is not finite')
        log(f"goal rejected: goal frame is 'map_{i}', expected 'world'")
    assert len(lines) == 2 and log.count == 2000 and log.suppressed == 1998
    clock.now = 1.5
    log('goal rejected: goal position [7, nan, 0] is not finite')
    assert lines[-1].endswith('(999 more like this since the last report)')


def test_a_long_report_is_cut_and_long_garbage_is_one_kind():
    lines, clock = [], Clock()
    log = ProblemLog(lines.append, clock=clock, max_chars=200)
    for n in range(300, 400):  # paths of 300..399 characters, each its own length
        log(f"policy update '/{'a' * n}' refused: checkpoint /{'a' * n} not found")
    assert len(lines) == 1 and log.suppressed == 99
    assert len(lines[0]) < 250 and lines[0].endswith('[649 characters]')


def test_the_kinds_remembered_are_bounded():
    lines, clock = [], Clock()
    log = ProblemLog(lines.append, max_kinds=8, clock=clock)
    for i in range(100):
        log(f'problem number {chr(65 + i % 26) * (i + 1)}')  # a new kind every time
    assert len(log.last) == 8 and len(lines) == 100


class FakeNode:
    def __init__(self):
        self.callbacks, self.raw = [], []

    def create_subscription(self, msg_type, topic, callback, qos, raw=False):
        self.callbacks.append(callback)
        self.raw.append(raw)


def _goal(i):
    return serialize_message(wire.pose_message((1.0, 0.5, i * 1e-3), wire.time_from_seconds(i)))


def test_goal_readers_take_bytes_deliver_each_goal_once_and_drop_garbage():
    node, got = FakeNode(), []
    sub = wire.AnyQosSubscription(node, PoseStamped, 'goal', got.append)
    assert node.raw == [True, True]  # the twin check compares bytes, not deserialized copies
    best_effort, latched = node.callbacks
    best_effort(_goal(1))
    latched(_goal(1))           # the latched writer's second copy: dropped
    best_effort(_goal(1))       # sent again: a real repeat
    latched(b'\x00\x01\x00\x00garbage')  # not a PoseStamped: counted, not raised
    assert [m.header.stamp.sec for m in got] == [1, 1]
    assert isinstance(got[0], PoseStamped) and got[0].pose.position.x == 1.0
    assert sub.duplicates == 1 and sub.malformed == 1


def test_a_flood_reaching_one_reader_keeps_the_twin_table_bounded(monkeypatch):
    """Goals a best-effort reader alone gets never meet a twin; they must not pile up."""
    clock = Clock()
    monkeypatch.setattr(wire, 'time', types.SimpleNamespace(monotonic=clock))
    node, got = FakeNode(), []
    sub = wire.AnyQosSubscription(node, PoseStamped, 'goal', got.append, window=2.0,
                                  max_pending=100)
    best_effort, latched = node.callbacks
    for i in range(1000):
        clock.now = i * 1e-3    # 1000 goals/s, all within one window
        best_effort(_goal(i))
        assert len(sub._pending) <= 100
    assert len(got) == 1000
    clock.now = 5.0             # past the window: the old keys go
    best_effort(_goal(5000))
    assert len(sub._pending) == 1
    latched(_goal(5000))        # and the twin check still works
    assert len(got) == 1001 and sub.duplicates == 1


@pytest.mark.dds
def test_observations_are_still_answered_and_both_nodes_work_through_a_goal_flood(tmp_path):
    seconds = 6.0
    f = run_flood_bench(seconds=seconds, rate=1000.0, log_dir=tmp_path)
    assert f['answers_flooded'] > 0 and f['answers_quiet'] > 0
    assert f['goals_sent'] > 1000
    assert f['answers_after'] == 20 and f['sim_steps_after'] >= 1, f
    # Bounded log: a handful of kinds, each at most once a second (not one line per goal).
    for name, lines in f['log_lines_during_flood'].items():
        assert lines <= 12 * (seconds + 2), (name, lines, f['logs'])


@pytest.mark.dds
def test_the_floor_floods_the_sim_but_no_goal_reaches_the_policy(tmp_path):
    f = run_flood_bench(seconds=3.0, rate=500.0, log_dir=tmp_path, policy_flooded=False)
    assert not f['policy_flooded'] and f['goals_sent'] > 500
    lines = f['log_lines_during_flood']
    policy = next(v for k, v in lines.items() if k.startswith('policy_node'))
    sim = next(v for k, v in lines.items() if k.startswith('sim_bridge'))
    assert policy == 0 and sim > 0, (lines, f['logs'])  # the sim logs the invalid goals
    assert f['answers_flooded'] > 0 and f['answers_after'] == 20
