"""
learner_node, policy_node updates and the whole loop, as processes over DDS (loopback).

The test process is a ROS participant of its own where it needs one (a probe that publishes
and listens); the learner is watched through its status.json and the files it writes.
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
import torch
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from dnce_ros.data import bag_fixtures, bag_topics

from sim_bridge import wire
from dnce_ros.orchestration.learn import read_json, read_progress, run_learning
from dnce_ros.control.policy import load_actor
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
from sim_bridge.tasks import get_spec
from training import checkpoint
from training.networks import TanhGaussianActor

pytestmark = pytest.mark.dds
SPEC = get_spec('fetch_reach')
# fetch_reach with small networks: success rises within ~1500 updates (Table 1 needs ~5000).
SMALL = {'hidden': '[128, 128]', 'batch_size': 128, 'learning_rate': 6e-4, 'min_replay': 1000}


@pytest.fixture
def ros():
    rclpy.init()
    yield
    rclpy.try_shutdown()


def test_learning_rises_through_the_multi_process_ros_loop(tmp_path):
    summary = run_learning('fetch_reach', robots=2, steps=5000, out_dir=tmp_path / 'run',
                           seed=1, eval_every=500, eval_episodes=20, overrides=SMALL,
                           timeout=600)
    assert json.loads((tmp_path / 'run' / 'summary.json').read_text()) == summary
    progress = read_progress(tmp_path / 'run')
    successes = [r['eval_success'] for r in progress]
    assert progress[0]['updates'] == 0 and successes[0] <= 0.15, progress
    assert max(successes[2:]) >= max(0.3, successes[0] + 0.25), progress
    assert summary['env_steps'] >= 5000 and summary['updates'] >= 3900
    # Two robots fed one learner, and it lost nothing.
    status = read_json(tmp_path / 'run' / 'status.json')
    assert set(status['robots']) == {'/robot_0', '/robot_1'}
    assert all(r['transitions'] > 500 for r in status['robots'].values())
    assert summary['lost_transitions'] == 0
    assert all(code == 0 for code in summary['exit_codes'].values()), summary['exit_codes']
    # Every policy node took new actors as they were announced.
    for i in range(2):
        log = (tmp_path / 'run' / 'logs' / f'policy_node_robot_{i}.log').read_text()
        assert log.count('actor updated from') >= 5


class Probe(Node):
    def __init__(self, namespace=''):
        super().__init__('probe', namespace=namespace)
        self.goal_pub = self.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        self.obs_pub = self.create_publisher(JointState, 'observation', wire.CONTROL_QOS)
        self.act_pub = self.create_publisher(JointState, 'action', wire.CONTROL_QOS)
        self.end_pub = self.create_publisher(DiagnosticArray, 'episode_end', wire.EVENT_QOS)
        self.update_pub = self.create_publisher(String, 'policy_update', wire.UPDATE_QOS)
        self.actions = {}
        self.create_subscription(JointState, 'action', self._on_action, wire.CONTROL_QOS)

    def _on_action(self, msg):
        self.actions.setdefault(wire.stamp_key(msg.header.stamp), np.array(msg.position))

    def spin(self, seconds=0.01):
        rclpy.spin_once(self, timeout_sec=seconds)

    def settle(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.spin(0.01)


def _write_actor(path, seed):
    torch.manual_seed(seed)
    actor = TanhGaussianActor(SPEC.obs_dim, SPEC.action_dim, (32, 32))
    checkpoint.save(path, {'actor': actor}, {}, {'task': 'fetch_reach',
                                                 'config': {'hidden': [32, 32]}})
    return load_actor(path, SPEC)


def test_policy_node_swaps_actors_between_steps_and_refuses_unreadable_files(tmp_path, ros):
    first = _write_actor(tmp_path / 'a.safetensors', 0)
    second = _write_actor(tmp_path / 'b.safetensors', 1)
    (tmp_path / 'garbage.safetensors').write_bytes(b'\x00' * 64)
    env = ros_environment()
    with ProcessGroup() as group:
        # The actors' own actions, to compare with actor a and b (no scripted last leg).
        policy = group.start('policy_node', {'checkpoint': str(tmp_path / 'a.safetensors'),
                                             'final_approach_radius': 0.0},
                             env=env, log_dir=tmp_path)
        probe = Probe()
        wait_until(lambda: probe.count_subscribers('observation') >= 1
                   and probe.count_subscribers('policy_update') >= 1, 30.0, probe.spin, group,
                   'policy_node')
        goal = np.add(SPEC.goal_low, SPEC.goal_high) / 2
        probe.goal_pub.publish(wire.pose_message(goal, wire.time_from_seconds(0)))
        probe.settle(0.5)
        rng = np.random.default_rng(0)
        sent = {}
        for k in range(1, 121):
            if k == 30:
                probe.update_pub.publish(String(data=str(tmp_path / 'b.safetensors')))
            if k == 70:
                probe.update_pub.publish(String(data=str(tmp_path / 'garbage.safetensors')))
            if k == 90:
                probe.update_pub.publish(String(data=str(tmp_path / 'missing.safetensors')))
            state = rng.normal(size=SPEC.state_dim) * 0.1 + np.r_[goal, np.zeros(7)]
            sent[k] = np.concatenate([state, SPEC.goal_from_position(goal)])
            stamp = wire.time_from_seconds(k * 0.04)
            probe.obs_pub.publish(wire.vector_message(state, SPEC.state_labels, stamp))
            key = wire.stamp_key(stamp)
            wait_until(lambda: key in probe.actions, 10.0, probe.spin, group,
                       f'the answer to observation {k}')
        assert policy.alive()
    which = []
    for k, obs in sent.items():
        action = probe.actions[wire.stamp_key(wire.time_from_seconds(k * 0.04))]
        a, b = first(obs[None])[0], second(obs[None])[0]
        assert np.allclose(action, a, atol=1e-5) or np.allclose(action, b, atol=1e-5), k
        which.append('b' if np.allclose(action, b, atol=1e-5) else 'a')
    switch = which.index('b')
    assert 29 <= switch < 60 and set(which[switch:]) == {'b'}, ''.join(which)
    log = policy.log_tail(400)
    refused = [line for line in log.splitlines() if 'refused, keeping the current actor' in line]
    assert len(refused) == 2, log
    assert 'garbage.safetensors' in refused[0] and 'not a readable safetensors' in refused[0]
    assert 'missing.safetensors' in refused[1] and 'does not exist' in refused[1]


def _stream(episodes, seed=0):
    """Messages of whole episodes as sim_bridge and policy_node send them."""
    rng = np.random.default_rng(seed)
    out, k, dt = [], 1, 40_000_000
    for steps in episodes:
        states = rng.normal(size=(steps + 1, SPEC.state_dim))
        actions = rng.uniform(-1, 1, size=(steps, SPEC.action_dim))
        for t in range(steps + 1):
            stamp = wire.time_from_seconds(k * dt / 1e9)
            out.append(('obs', wire.vector_message(states[t], SPEC.state_labels, stamp)))
            if t < steps:
                out.append(('act', wire.vector_message(actions[t], SPEC.action_labels,
                                                       stamp)))
                k += 1
        out.append(('end', wire.episode_end_message(
            wire.time_from_seconds(k * dt / 1e9), 0, steps, False, 'time_limit', 0.1)))
        k += 1
        yield states, actions, out
        out = []


def test_learner_assembles_exact_episodes_from_duplicates_and_disorder(tmp_path, ros):
    env = ros_environment()
    out = tmp_path / 'learner'
    with ProcessGroup() as group:
        learner = group.start('learner_node', {'out_dir': str(out), 'min_replay': 10**6,
                                               'replay_capacity': 10**6, 'eval_every': 10**9,
                                               'status_period': 0.2}, env=env, log_dir=tmp_path)
        probe = Probe()
        wait_until(lambda: probe.count_subscribers('observation') >= 1
                   and probe.count_subscribers('action') >= 2  # the learner and the probe
                   and probe.count_subscribers('episode_end') >= 1, 60.0, probe.spin, group,
                   'learner_node')
        rng = np.random.default_rng(1)
        expected = []
        pubs = {'obs': probe.obs_pub, 'act': probe.act_pub, 'end': probe.end_pub}
        for n, (states, actions, msgs) in enumerate(_stream([20, 7, 33, 5])):
            expected.append((states, actions))
            if n == 3:  # the last one in order, after an action that answers no observation
                first = msgs[0][1].header.stamp
                probe.act_pub.publish(wire.vector_message(
                    np.zeros(4), SPEC.action_labels,
                    Time(sec=first.sec, nanosec=first.nanosec + 1)))
                order = range(len(msgs))
            else:
                # Every message twice (sim_bridge re-sends, policy_node answers again), the
                # order shuffled across topics, the end among the rest.
                msgs = msgs + msgs
                order = rng.permutation(len(msgs))
            for i in order:
                kind, msg = msgs[i]
                pubs[kind].publish(msg)
            probe.settle(0.05)
        wait_until(lambda: (read_json(out / 'status.json') or {}).get('episodes') == 4, 30.0,
                   probe.spin, group, 'four episodes')
        learner.proc.send_signal(signal.SIGINT)  # a clean stop writes replay.npz
        learner.proc.wait(30)
    status = read_json(out / 'status.json')
    robot = status['robots']['/']
    assert robot['transitions'] == 65 and robot.get('lost_transitions', 0) == 0, robot
    assert robot['duplicate_observations'] == 63 and robot['duplicate_actions'] == 60
    assert robot['duplicate_ends'] == 3 and robot['unmatched_actions'] == 1
    with np.load(out / 'replay.npz') as replay:
        starts, steps = replay['episode_start'], replay['episode_steps']
        assert list(steps) == [20, 7, 33, 5]
        for (states, actions), start, n in zip(expected, starts, steps):
            np.testing.assert_array_equal(replay['states'][start:start + n + 1],
                                          states.astype(np.float32))
            np.testing.assert_array_equal(replay['actions'][start:start + n],
                                          actions.astype(np.float32))


def _prefill_bag(path, steps=1200):
    bag_fixtures.write_rollout_bag(path, SPEC,
                                   bag_fixtures.random_rollouts('fetch_reach', steps, seed=2))
    return path


def test_sigkill_during_a_checkpoint_write_keeps_the_last_one_and_restart_resumes(tmp_path):
    bag = _prefill_bag(tmp_path / 'bag')
    out = tmp_path / 'learner'
    params = {'out_dir': str(out), 'bags': f'[{bag}]', 'min_replay': 1000,
              'checkpoint_every': 1, 'actor_every': 10**6, 'eval_every': 10**9,
              'status_period': 0.2, 'device': 'cpu'}
    ckpt, tmp = out / 'checkpoint.safetensors', out / 'checkpoint.safetensors.tmp'
    env = ros_environment()
    caught = False
    for attempt in range(3):
        with ProcessGroup() as group:
            learner = group.start('learner_node', params, env=env,
                                  log_dir=tmp_path / f'try{attempt}')
            wait_until(ckpt.exists, 120.0, group=group, what='a first checkpoint')
            deadline = time.monotonic() + 30
            while not tmp.exists() and time.monotonic() < deadline:
                time.sleep(0.0005)
            os.kill(learner.proc.pid, signal.SIGKILL)  # in the middle of writing
            learner.proc.wait(10)
        caught = tmp.exists()
        if caught:
            break
    assert caught, 'never caught the learner writing a checkpoint'
    tensors, meta = checkpoint.read(ckpt)  # the previous checkpoint is whole
    killed_at = meta['counters']['updates']
    assert killed_at >= 1 and 'critic.g_encoder.0.weight' in tensors
    with ProcessGroup() as group:
        restart = {k: v for k, v in params.items() if k != 'bags'}
        started = time.time()
        learner = group.start('learner_node', {**restart, 'checkpoint_every': 50},
                              env=env, log_dir=tmp_path / 'restart')
        # The killed run's last status.json is still there: wait for the new one's.

        def restarted():
            status = read_json(out / 'status.json') or {}
            return status.get('time', 0) > started and status.get('updates', 0) > killed_at
        wait_until(restarted, 120.0, group=group, what='updates after the restart')
        status = read_json(out / 'status.json')
    assert f'resumed from {ckpt} at update {killed_at}' in learner.log_tail(50)
    assert status['resumed_from']['updates'] == killed_at
    assert status['replay_transitions'] == 1200 and status['env_steps'] == 1200


def test_learner_refuses_a_bag_without_a_needed_topic(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    bag = tmp_path / 'partial'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        store = bag_topics.typestore()
        writer.add_connection('/observation', 'sensor_msgs/msg/JointState', typestore=store)
        writer.add_connection('/tf', 'tf2_msgs/msg/TFMessage', typestore=store)
    proc = subprocess.run([sys.executable, '-m', 'dnce_ros.nodes.learner_node', '--ros-args', '-p',
                           f'out_dir:={tmp_path / "out"}', '-p', f'bags:=[{bag}]'],
                          env=ros_environment(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert ('missing the topics the learner needs: /action (sensor_msgs/msg/JointState), '
            '/episode_end (diagnostic_msgs/msg/DiagnosticArray)') in proc.stderr
