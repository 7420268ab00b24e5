"""
Nodes killed with SIGKILL mid-run and started again: the others carry on, nothing lost.

Each test is several processes over DDS (loopback): a lockstep sim resumes with a new
policy_node (it re-sends the unanswered observation), a policy_node outlives its sim and drives
the next one, and a learner resumes from its last complete checkpoint and replay, counting
what died with it. A damaged replay or checkpoint is handled without ROS.
"""
import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState

from dnce_ros.data import bag_fixtures
from dnce_ros.orchestration.learn import read_json
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
from sim_bridge import wire
from sim_bridge.tasks import get_spec

pytestmark = pytest.mark.dds
SPEC = get_spec('fetch_reach')
# Long episodes, so a kill lands in the middle of one.
LONG = {'task': 'fetch_reach', 'seed': 3, 'end_on_success': False, 'max_episode_steps': 400}


@pytest.fixture
def ros():
    rclpy.init()
    yield
    rclpy.try_shutdown()


class Watcher:
    """Sends the goal (latched) and watches observations and episode ends."""

    def __init__(self):
        self.node = rclpy.create_node('restart_probe')
        self.goal_pub = self.node.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        self.stamps: list[tuple[float, int]] = []  # (arrival, stamp) of each new stamp
        self.ends: list[dict] = []
        self.node.create_subscription(JointState, 'observation', self._on_obs,
                                      wire.CONTROL_QOS)
        self.node.create_subscription(DiagnosticArray, 'episode_end',
                                      lambda m: self.ends.append(wire.parse_episode_end(m)),
                                      wire.EVENT_QOS)

    def _on_obs(self, msg):
        key = wire.stamp_key(msg.header.stamp)
        if not self.stamps or key > self.stamps[-1][1]:
            self.stamps.append((time.monotonic(), key))

    def spin(self, seconds=0.02):
        rclpy.spin_once(self.node, timeout_sec=seconds)

    def graph_ready(self):
        # The sim takes actions, the policy observations (this probe is the other reader).
        return (self.node.count_subscribers('action') >= 1
                and self.node.count_subscribers('observation') >= 2
                and self.node.count_publishers('action') >= 1)

    def send_goal(self):
        goal = np.add(SPEC.goal_low, SPEC.goal_high) / 2
        self.goal_pub.publish(wire.pose_message(goal, wire.time_from_seconds(0)))


def _kill_mid_episode(watcher, group, child) -> int:
    """
    Send a goal, let 60 steps run, SIGKILL ``child``; return the steps seen once none arrive.

    Observations the sim sent before the kill may still be on their way to the watcher (many
    under load), so the count is taken when 0.5 s pass without one (at most 5 s of draining).
    """
    wait_until(lambda: watcher.graph_ready(), 60.0, watcher.spin, group,
               'sim_bridge and policy_node')
    watcher.send_goal()
    wait_until(lambda: len(watcher.stamps) > 60, 60.0, watcher.spin, group,
               'the episode to run')
    os.kill(child.proc.pid, signal.SIGKILL)
    child.proc.wait(10)
    group.children.remove(child)
    seen, quiet_since, deadline = len(watcher.stamps), time.monotonic(), time.monotonic() + 5.0
    while time.monotonic() - quiet_since < 0.5 and time.monotonic() < deadline:
        watcher.spin()
        if len(watcher.stamps) != seen:
            seen, quiet_since = len(watcher.stamps), time.monotonic()
    return seen


def test_a_killed_policy_node_is_replaced_and_the_lockstep_episode_completes(tmp_path, ros):
    env = ros_environment()
    watcher = Watcher()
    with ProcessGroup() as group:
        sim = group.start('sim_bridge', LONG, env=env, log_dir=tmp_path)
        first = group.start('policy_node', {'task': 'fetch_reach'}, env=env,
                            log_dir=tmp_path / 'first')
        settled = _kill_mid_episode(watcher, group, first)
        deadline = time.monotonic() + 1.0  # a sim running on would step ~100 times in this
        while time.monotonic() < deadline:
            watcher.spin()
        assert len(watcher.stamps) == settled, 'the sim must wait for an answer, not run on'
        assert sim.alive() and not watcher.ends
        group.start('policy_node', {'task': 'fetch_reach'}, env=env, log_dir=tmp_path / 'new')
        wait_until(lambda: watcher.ends, 120.0, watcher.spin, group, 'the episode to end')
        end = watcher.ends[0]
        # Every step of the episode was made, across the two policy nodes.
        assert end['reason'] != 'reset' and end['steps'] == LONG['max_episode_steps'], end
        watcher.node.destroy_node()


def test_policy_node_outlives_a_killed_sim_and_drives_the_next_one_at_once(tmp_path, ros):
    env = ros_environment()
    watcher = Watcher()
    with ProcessGroup() as group:
        sim = group.start('sim_bridge', LONG, env=env, log_dir=tmp_path / 'first')
        policy = group.start('policy_node', {'task': 'fetch_reach'}, env=env, log_dir=tmp_path)
        _kill_mid_episode(watcher, group, sim)
        assert policy.alive()
        # The new sim takes the latched goal and is driven to it (it ends on success).
        group.start('sim_bridge', {'task': 'fetch_reach', 'seed': 4}, env=env,
                    log_dir=tmp_path / 'new')
        wait_until(lambda: watcher.ends, 120.0, watcher.spin, group, 'the new sim\'s episode')
        assert watcher.ends[0]['reason'] == 'success', watcher.ends
        assert policy.alive()
        watcher.node.destroy_node()


def _episode_messages(first_step, count, steps, number0, rng):
    """Whole episodes as sim_bridge and policy_node send them, numbered from ``number0``."""
    out, k, dt = [], first_step, 40_000_000
    for n in range(count):
        states = rng.normal(size=(steps + 1, SPEC.state_dim))
        actions = rng.uniform(-1, 1, size=(steps, SPEC.action_dim))
        for t in range(steps + 1):
            stamp = wire.time_from_seconds(k * dt / 1e9)
            out.append(('obs', wire.vector_message(states[t], SPEC.state_labels, stamp)))
            if t < steps:
                out.append(('act', wire.vector_message(actions[t], SPEC.action_labels, stamp)))
                k += 1
        out.append(('end', wire.episode_end_message(
            wire.time_from_seconds(k * dt / 1e9), number0 + n, steps, False, 'time_limit',
            0.1)))
        k += 1
    return out, k


class Feeder:
    def __init__(self):
        self.node = rclpy.create_node('feeder')
        self.pubs = {'obs': self.node.create_publisher(JointState, 'observation',
                                                       wire.CONTROL_QOS),
                     'act': self.node.create_publisher(JointState, 'action', wire.CONTROL_QOS),
                     'end': self.node.create_publisher(DiagnosticArray, 'episode_end',
                                                       wire.EVENT_QOS)}

    def spin(self, seconds=0.02):
        rclpy.spin_once(self.node, timeout_sec=seconds)

    def matched(self):
        return all(p.get_subscription_count() >= 1 for p in self.pubs.values())

    def send(self, messages):
        for kind, msg in messages:
            self.pubs[kind].publish(msg)


def test_a_killed_learner_resumes_from_its_checkpoint_and_counts_what_died_with_it(
        tmp_path, ros):
    bag = tmp_path / 'bag'
    bag_fixtures.write_rollout_bag(bag, SPEC, bag_fixtures.random_rollouts('fetch_reach', 1200,
                                                                           seed=5))
    out = tmp_path / 'learner'
    # 0.1 updates per transition: the 20 owed by the bag make a checkpoint (at update 19), the
    # 80 live transitions after it too few for another: they die with the SIGKILL.
    params = {'out_dir': str(out), 'bags': f'[{bag}]', 'min_replay': 1000,
              'updates_per_env_step': 0.1, 'checkpoint_every': 20, 'actor_every': 10**6,
              'hidden': '[16, 16]', 'batch_size': 32, 'eval_every': 10**9,
              'status_period': 0.2, 'device': 'cpu'}
    env = ros_environment()
    rng = np.random.default_rng(0)
    feeder = Feeder()

    def status():
        return read_json(out / 'status.json') or {}

    def both_matched():
        # Each side matches the other on its own: a volatile reader drops what a writer sent
        # before the reader knew it, so the burst waits for the learner's side too (its
        # status counts the publishers it has matched). A restarted learner showed it: its
        # observations arrived, the actions and episode ends sent right after them did not.
        publishers = status().get('robots', {}).get('/', {}).get('publishers', {})
        return feeder.matched() and all(publishers.get(k, 0) >= 1 for k in
                                        ('observation', 'action', 'episode_end'))
    with ProcessGroup() as group:
        learner = group.start('learner_node', params, env=env, log_dir=tmp_path / 'first')
        wait_until(lambda: status().get('updates') == 20
                   and status().get('checkpoint_updates', -1) > 0, 120.0, feeder.spin, group,
                   'the checkpoint of the bag')
        wait_until(both_matched, 60.0, feeder.spin, group, 'the learner to subscribe')
        messages, k = _episode_messages(1, 4, 20, 0, rng)
        feeder.send(messages)
        wait_until(lambda: status().get('env_steps') == 1280, 60.0, feeder.spin, group,
                   'the live episodes')
        os.kill(learner.proc.pid, signal.SIGKILL)
        learner.proc.wait(10)
    # Two episodes end while no learner runs; then it starts again, same command line.
    with ProcessGroup() as group:
        learner = group.start('learner_node', params, env=env, log_dir=tmp_path / 'again')
        wait_until(lambda: status().get('restart'), 120.0, feeder.spin, group,
                   'the restarted learner')
        first = status()
        assert first['resumed_from']['env_steps'] == 1200
        assert first['env_steps'] == 1200 and first['replay_transitions'] == 1200, \
            'the bag must not be read twice'
        assert first['restart']['lost_transitions'] == 80
        wait_until(both_matched, 60.0, feeder.spin, group, 'the learner to subscribe')
        messages, _ = _episode_messages(k + 2 * 21, 2, 15, 6, rng)
        feeder.send(messages)
        wait_until(lambda: status().get('env_steps') == 1230, 60.0, feeder.spin, group,
                   'episodes after the restart')
        robot = status()['robots']['/']
        assert robot['missed_episodes'] == 2 and robot['transitions'] == 30, robot
        learner.proc.send_signal(signal.SIGINT)
        learner.proc.wait(60)
    log = (tmp_path / 'again' / 'learner_node.log').read_text()
    assert 'already in the resumed replay, not read again' in log
    assert '80 transitions were lost with it' in log
    with np.load(out / 'replay.npz') as replay:
        assert int(replay['episode_steps'].sum()) == 1230
    feeder.node.destroy_node()


def _small_run(out):
    from training.config import TrainConfig, default_config_path
    from training.learner_core import LearnerCore
    config = TrainConfig.from_yaml(default_config_path(), task='fetch_reach', hidden=(16, 16),
                                   batch_size=16, min_replay=50, eval_every=10**9)
    messages = []
    core = LearnerCore(config, out, 'cpu', resume=True, log=messages.append)
    return core, messages


def test_a_truncated_replay_is_reported_and_the_run_resumes_from_its_checkpoint(tmp_path):
    core, _ = _small_run(tmp_path)
    rng = np.random.default_rng(0)
    for _ in range(5):
        core.add_episode(rng.normal(size=(21, SPEC.state_dim)),
                         rng.uniform(-1, 1, size=(20, SPEC.action_dim)))
    for _ in range(10):
        core.update()
    core.save_checkpoint()
    replay = tmp_path / 'replay.npz'
    for damage in ('truncate', 'garbage'):
        data = replay.read_bytes()
        if damage == 'truncate':
            (tmp_path / 'replay.npz').write_bytes(data[:len(data) // 2])
        else:
            (tmp_path / 'replay.npz').write_bytes(b'not a zip file at all' * 10)
        resumed, messages = _small_run(tmp_path)
        assert resumed.updates == 10 and resumed.env_steps == 100
        assert resumed.replay.num_transitions == 0
        assert len(messages) == 1 and f'replay {replay} not loaded' in messages[0], messages
        assert 'empty replay' in messages[0]
        replay.write_bytes(data)
    with zipfile.ZipFile(replay) as z:
        assert z.testzip() is None


def test_a_corrupt_checkpoint_stops_the_learner_with_a_hint_and_resume_false_starts_fresh(
        tmp_path):
    out = tmp_path / 'run'
    out.mkdir()
    (out / 'checkpoint.safetensors').write_bytes(b'\x00' * 100)
    cmd = [sys.executable, '-m', 'dnce_ros.nodes.learner_node', '--ros-args', '-p',
           f'out_dir:={out}', '-p', 'eval_every:=1000000000', '-p', 'hidden:=[16, 16]']
    proc = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 2, proc.stderr
    assert 'not a readable safetensors file' in proc.stderr
    assert 'resume:=false' in proc.stderr
    with ProcessGroup() as group:
        group.start('learner_node', {'out_dir': str(out), 'resume': False,
                                     'eval_every': 10**9, 'hidden': '[16, 16]',
                                     'status_period': 0.2}, env=ros_environment(),
                    log_dir=tmp_path)
        wait_until(lambda: (read_json(out / 'status.json') or {}).get('actor'), 120.0,
                   group=group, what='a fresh start')
    status = json.loads((out / 'status.json').read_text())
    assert status['env_steps'] == 0 and status['resumed_from'] is None
