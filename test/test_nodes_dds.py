"""
sim_bridge and policy_node as separate processes over real DDS (loopback only).

The test process is itself a separate ROS participant: it sends goals, observations and bad
messages, and reads the nodes' output.
"""
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
import rclpy.executors
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from sim_bridge import wire
from dnce_ros.orchestration.demo import DemoClient, run_goals, sample_goals, wait_for_graph
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
from sim_bridge.tasks import get_spec

pytestmark = pytest.mark.dds
SPEC = get_spec('fetch_reach')


@pytest.fixture
def ros_context():
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def test_arm_reaches_goals_sent_from_another_process(tmp_path, ros_context):
    env = ros_environment()
    with ProcessGroup() as group:
        group.start('sim_bridge', {'task': 'fetch_reach', 'seed': 5}, env=env, log_dir=tmp_path)
        group.start('policy_node', {'task': 'fetch_reach'}, env=env, log_dir=tmp_path)
        client = DemoClient()  # uses the default context, initialised below
        try:
            wait_for_graph(client, group)
            results = run_goals(client, group, sample_goals('fetch_reach', 10, seed=99))
        finally:
            client.destroy_node()
        group.check()
    reached = [r['final_distance'] < 0.05 for r in results]
    assert sum(reached) >= 8, results
    # Every action answered an observation of the sim with the same stamp.
    assert client.latencies_ns, 'no action was paired with an observation by stamp'


def test_first_observation_of_each_episode_is_answered_for_its_own_goal(tmp_path, ros_context):
    """The sim publishes each episode's goal just before its first observation (same stamp)."""
    from dnce_ros.control.policy import default_checkpoint, load_actor
    env = ros_environment()
    node = Node('episode_probe', context=ros_context)
    goals, states, actions = {}, {}, {}
    node.create_subscription(PoseStamped, 'goal', lambda m: goals.__setitem__(
        wire.stamp_key(m.header.stamp), wire.goal_position_from_pose(m, 'fetch_reach')),
        wire.GOAL_QOS)
    node.create_subscription(JointState, 'observation', lambda m: states.setdefault(
        wire.stamp_key(m.header.stamp), np.array(m.position)), wire.CONTROL_QOS)
    node.create_subscription(JointState, 'action', lambda m: actions.__setitem__(
        wire.stamp_key(m.header.stamp), np.array(m.position)), wire.CONTROL_QOS)
    executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    with ProcessGroup() as group:
        # The learned actor's own answers (no last leg), to compare with the actor here.
        group.start('policy_node', {'task': 'fetch_reach', 'final_approach_radius': 0.0},
                    env=env, log_dir=tmp_path)
        wait_until(lambda: node.count_subscribers('goal') >= 3
                   and node.count_subscribers('observation') >= 1, 60.0,
                   lambda s: executor.spin_once(timeout_sec=s), group, 'policy_node')
        group.start('sim_bridge', {'task': 'fetch_reach', 'seed': 11, 'auto_reset': True,
                                   'sample_goals': True, 'max_episode_steps': 12},
                    env=env, log_dir=tmp_path)
        answered = lambda: sum(k in actions for k in goals)  # noqa: E731
        wait_until(lambda: answered() >= 25, 120.0,
                   lambda s: executor.spin_once(timeout_sec=s), group, '25 episodes')
        group.check()
    executor.shutdown()
    node.destroy_node()
    actor = load_actor(default_checkpoint('fetch_reach'), SPEC)
    order = sorted(goals)
    checked = 0
    for previous, stamp in zip(order, order[1:]):
        if stamp not in actions or stamp not in states:
            continue
        own, old = (actor(np.concatenate([states[stamp], SPEC.goal_from_position(g)])[None])[0]
                    for g in (goals[stamp], goals[previous]))
        assert not np.allclose(own, old, atol=1e-4)  # the two goals call for other actions
        np.testing.assert_allclose(actions[stamp], own, atol=1e-5,
                                   err_msg=f'episode starting at {stamp} ns')
        checked += 1
    assert checked >= 20


def test_policy_node_exits_cleanly_on_ctrl_c_while_answering(tmp_path, ros_context):
    env = ros_environment()
    with ProcessGroup() as group:
        sim = group.start('sim_bridge', {'task': 'fetch_reach', 'auto_reset': True,
                                         'sample_goals': True}, env=env, log_dir=tmp_path)
        policy = group.start('policy_node', {'task': 'fetch_reach'}, env=env, log_dir=tmp_path)
        node = Node('shutdown_probe', context=ros_context)
        actions = []
        node.create_subscription(JointState, 'action', actions.append, wire.CONTROL_QOS)
        wait_until(lambda: len(actions) > 50, 60.0, lambda s: rclpy.spin_once(
            node, executor=rclpy.executors.SingleThreadedExecutor(context=ros_context),
            timeout_sec=s), group, 'actions')
        node.destroy_node()
        # SIGINT mid-episode, with the control path, forecast and loader threads running.
        assert policy.stop() == 0, policy.log_tail(30)
        assert 'terminate called' not in policy.log_tail(30)
        assert sim.alive()


@pytest.fixture(autouse=True)
def default_context():
    rclpy.init()
    yield
    rclpy.try_shutdown()


class Probe(Node):
    def __init__(self):
        super().__init__('probe')
        self.goal_pub = self.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        self.obs_pub = self.create_publisher(JointState, 'observation', wire.CONTROL_QOS)
        self.act_pub = self.create_publisher(JointState, 'action', wire.CONTROL_QOS)
        self.actions = {}
        self.observations = []
        self.create_subscription(JointState, 'action', self._on_action, wire.CONTROL_QOS)
        self.create_subscription(JointState, 'observation', self.observations.append,
                                 wire.CONTROL_QOS)

    def _on_action(self, msg):
        self.actions[wire.stamp_key(msg.header.stamp)] = np.array(msg.position)

    def spin(self, seconds):
        rclpy.spin_once(self, timeout_sec=seconds)

    def ask(self, state, seconds, group):
        # Re-send (same stamp) until answered, as sim_bridge does: the first copy can beat
        # the latched goal or discovery to the policy and go unanswered.
        stamp = wire.time_from_seconds(seconds)
        key = wire.stamp_key(stamp)
        for _ in range(50):
            self.obs_pub.publish(wire.vector_message(state, SPEC.state_labels, stamp))
            try:
                wait_until(lambda: key in self.actions, 0.2, self.spin, group, 'an action')
                return self.actions[key]
            except TimeoutError:
                continue
        raise TimeoutError(f'no action for the observation stamped {seconds} s')


def _settle(probe, seconds=1.0):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        probe.spin(0.02)


def test_policy_node_survives_bad_goals_and_observations(tmp_path):
    env = ros_environment()
    with ProcessGroup() as group:
        policy = group.start('policy_node', {'task': 'fetch_reach'}, env=env, log_dir=tmp_path)
        probe = Probe()
        wait_until(lambda: probe.count_subscribers('observation') >= 1
                   and probe.count_subscribers('goal') >= 1, 30.0, probe.spin, group,
                   'policy_node')
        good = np.add(SPEC.goal_low, SPEC.goal_high) / 2
        probe.goal_pub.publish(wire.pose_message(good, wire.time_from_seconds(0)))
        state = np.linspace(-0.1, 0.1, SPEC.state_dim) + np.r_[good, np.zeros(7)]
        first = probe.ask(state, 1.0, group)

        nan_goal = wire.pose_message(good, wire.time_from_seconds(0))
        nan_goal.pose.position.y = float('nan')
        probe.goal_pub.publish(nan_goal)
        _settle(probe, 0.5)
        probe.goal_pub.publish(wire.pose_message(good + 0.05, wire.time_from_seconds(0),
                                                 frame='map'))
        _settle(probe, 0.5)
        probe.goal_pub.publish(wire.pose_message((9.0, 9.0, 9.0),
                                                 wire.time_from_seconds(0)))
        _settle(probe, 0.5)
        probe.obs_pub.publish(wire.vector_message(np.zeros(7), ['x'] * 7,
                                                  wire.time_from_seconds(2.0)))
        _settle(probe, 0.5)
        again = probe.ask(state, 3.0, group)
        assert policy.alive()
        np.testing.assert_array_equal(again, first)  # the previous goal stayed
        assert wire.stamp_key(wire.time_from_seconds(2.0)) not in probe.actions
        probe.destroy_node()
    log = policy.log_tail(200)
    warnings = [line for line in log.splitlines() if 'goal rejected' in line]
    assert len(warnings) == 3, log
    assert 'is not finite' in warnings[0]
    assert "goal frame is 'map', expected 'world'" in warnings[1]
    assert 'goal outside the goal space' in warnings[2] and 'not in [' in warnings[2]
    assert 'observation has 7 values, expected 10' in log


def test_sim_bridge_pairs_actions_by_stamp_and_survives_bad_actions(tmp_path):
    env = ros_environment()
    with ProcessGroup() as group:
        sim = group.start('sim_bridge', {'task': 'fetch_reach', 'resend_period': 0.1},
                          env=env, log_dir=tmp_path)
        probe = Probe()
        wait_until(lambda: probe.count_subscribers('goal') >= 1
                   and probe.count_publishers('observation') >= 1, 30.0, probe.spin, group,
                   'sim_bridge')
        goal = np.array(SPEC.goal_high) - 0.02
        probe.goal_pub.publish(wire.pose_message(goal, wire.time_from_seconds(0)))
        wait_until(lambda: probe.observations, 10.0, probe.spin, group, 'an observation')
        first = probe.observations[-1]
        stamp = first.header.stamp
        # Wrong length, NaN, and a stale stamp: none may step the sim.
        probe.act_pub.publish(wire.vector_message(np.zeros(3), 'abc', stamp))
        probe.act_pub.publish(wire.vector_message([np.nan, 0, 0, 0], 'abcd', stamp))
        probe.act_pub.publish(wire.vector_message(np.ones(4), 'abcd',
                                                  wire.time_from_seconds(99.0)))
        _settle(probe, 0.5)
        stamps = {wire.stamp_key(o.header.stamp) for o in probe.observations}
        assert stamps == {wire.stamp_key(stamp)}  # only re-sends of the first observation
        probe.act_pub.publish(wire.vector_message(np.ones(4), 'abcd', stamp))
        wait_until(lambda: wire.stamp_key(probe.observations[-1].header.stamp)
                   != wire.stamp_key(stamp), 10.0, probe.spin, group, 'the next step')
        step = probe.observations[-1]
        assert wire.stamp_key(step.header.stamp) == round(SPEC.control_dt * 1e9)
        assert np.linalg.norm(np.subtract(step.position[:3], first.position[:3])) > 1e-3
        assert sim.alive()
        probe.destroy_node()
    log = sim.log_tail(200)
    assert 'action has 3 values, expected 4' in log
    assert 'non-finite' in log


@pytest.mark.parametrize('checkpoint, reason', [('/nonexistent/ckpt.safetensors',
                                                 'does not exist'),
                                                ('BAD', 'not a readable safetensors file')])
def test_policy_node_stops_at_start_on_a_bad_checkpoint(tmp_path, checkpoint, reason):
    if checkpoint == 'BAD':
        checkpoint = str(tmp_path / 'bad.safetensors')
        (tmp_path / 'bad.safetensors').write_text('garbage')
    proc = subprocess.run([sys.executable, '-m', 'dnce_ros.nodes.policy_node', '--ros-args', '-p',
                           f'checkpoint:={checkpoint}'], env=ros_environment(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    # One plain line for the terminal, and the same through the ROS logger (rosout, log file).
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    plain = [line for line in lines if line.startswith('policy_node: ')]
    logged = [line for line in lines if '[policy_node]: configure failed: ' in line]
    assert len(plain) == 1 and reason in plain[0], proc.stderr
    assert len(logged) == 1 and reason in logged[0] and len(lines) == 2, proc.stderr


def test_unknown_task_stops_sim_bridge_with_the_valid_names():
    proc = subprocess.run([sys.executable, '-m', 'sim_bridge.node', '--ros-args', '-p',
                           'task:=fetch_teleport'], env=ros_environment(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "unknown task 'fetch_teleport'; valid tasks: fetch_reach" in proc.stderr


def test_demo_exits_non_zero_when_a_node_dies(tmp_path):
    proc = subprocess.run([sys.executable, '-m', 'dnce_ros.cli.main', 'demo', '--goals', '2',
                           '--checkpoint', str(tmp_path / 'missing.safetensors')],
                          env=ros_environment(), capture_output=True, text=True, timeout=180)
    # `dnce demo` refuses a missing checkpoint before it starts anything...
    assert proc.returncode == 2 and 'missing.safetensors does not exist' in proc.stderr
    # ...and the orchestration below it stops when a node dies (here: policy_node at start).
    code = ('from dnce_ros.orchestration.demo import run_demo\n'
            f'run_demo(goals=2, checkpoint={str(tmp_path / "missing.safetensors")!r})')
    proc = subprocess.run([sys.executable, '-c', code], env=ros_environment(),
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode != 0
    assert 'ChildDied: policy_node exited with code 2' in proc.stderr, proc.stderr[-2000:]


def test_params_file_is_read(tmp_path):
    params = tmp_path / 'policy.yaml'
    params.write_text('/**/policy_node:\n  ros__parameters:\n'
                      f'    checkpoint: {tmp_path / "from_yaml.safetensors"}\n')
    proc = subprocess.run([sys.executable, '-m', 'dnce_ros.nodes.policy_node', '--ros-args',
                           '--params-file', str(params)], env=ros_environment(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and 'from_yaml.safetensors does not exist' in proc.stderr


def test_realtime_mode_reaches_a_goal_at_a_fixed_rate(tmp_path):
    env = ros_environment()
    with ProcessGroup() as group:
        group.start('sim_bridge', {'task': 'fetch_reach', 'mode': 'realtime', 'rate': 50.0},
                    env=env, log_dir=tmp_path)
        group.start('policy_node', {'task': 'fetch_reach'}, env=env, log_dir=tmp_path)
        client = DemoClient()
        try:
            wait_for_graph(client, group)
            results = run_goals(client, group, sample_goals('fetch_reach', 3, seed=7))
        finally:
            client.destroy_node()
    # One action of delay (the sim holds the latest answer) does not stop a reach.
    assert all(r['success'] for r in results), results
