"""rosbag2 round trips for the learner: record live, write independently, damage, train."""
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node

from dnce_ros.data import bag_fixtures, bag_reader, bag_topics

from sim_bridge import wire
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
from sim_bridge.tasks import get_spec

SPEC = get_spec('fetch_reach')


def _train(bag_dirs, out, *extra):
    """Run ``dnce train --bag`` with tiny networks (and, unless given, 20 updates)."""
    extra = extra or ('--updates', '20')
    return subprocess.run(
        [sys.executable, '-m', 'dnce_ros.cli.main', 'train', '--bag', *map(str, bag_dirs), '--out',
         str(out), '--min-replay', '50', '--batch-size', '16', '--eval-episodes', '1',
         '--set', 'hidden=[32,32]', '--set', 'bins=5', '--device', 'cpu', '--quiet', *extra],
        capture_output=True, text=True, timeout=300, env={**os.environ, 'OMP_NUM_THREADS': '1'})


def _storage_file(bag):
    return next(p for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))


class EndCounter(Node):
    def __init__(self):
        super().__init__('end_counter')
        self.ends = []
        self.written = {}  # recorder node -> {topic: messages written}
        self.create_subscription(DiagnosticArray, 'episode_end', self.ends.append,
                                 wire.EVENT_QOS)
        self.create_subscription(DiagnosticArray, wire.DIAGNOSTICS_TOPIC, self.on_diagnostics,
                                 wire.DIAGNOSTICS_QOS)

    def on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.endswith(': recorder'):
                self.written[status.name] = {kv.key: int(kv.value) for kv in status.values}

    def recording(self, topic, recorders):
        return (len(self.written) >= recorders
                and all(c.get(topic, 0) > 0 for c in self.written.values()))


@pytest.mark.dds
def test_live_recording_round_trips_in_mcap_and_sqlite3(tmp_path):
    env = ros_environment()
    rclpy.init()
    try:
        with ProcessGroup() as group:
            recorders = [group.start('bag_recorder', {'out': str(tmp_path / storage),
                                                      'storage': storage}, env=env,
                                     log_dir=tmp_path / f'logs_{storage}',
                                     extra_args=['-r', f'__node:=recorder_{storage}'])
                         for storage in bag_topics.STORAGES]
            counter = EndCounter()
            wait_until(lambda: counter.count_publishers('episode_end') == 0
                       and counter.count_subscribers('episode_end') >= 3, 60.0,
                       lambda s: rclpy.spin_once(counter, timeout_sec=s), group, 'recorders')
            # DDS delivers nothing sent before a publisher matched a subscriber, and on a
            # loaded machine a recorder can take seconds to match a new participant. The
            # lockstep sim re-sends its first observation until answered: once both
            # recorders have written it, they are matched, and the policy may start.
            sim = group.start('sim_bridge', {'auto_reset': True, 'sample_goals': True,
                                             'max_episode_steps': 20, 'end_on_success': False,
                                             'seed': 3}, env=env, log_dir=tmp_path / 'logs')
            wait_until(lambda: counter.recording('/observation', len(recorders)), 60.0,
                       lambda s: rclpy.spin_once(counter, timeout_sec=s), group,
                       'both recorders writing observations')
            policy = group.start('policy_node', {'training': True}, env=env,
                                 log_dir=tmp_path / 'logs')
            wait_until(lambda: counter.count_publishers('action') >= 1, 60.0,
                       lambda s: rclpy.spin_once(counter, timeout_sec=s), group, 'policy_node')
            # The recorders must match the policy's action writer too: at ~14 episodes/s
            # a fixed second's wait lost 20 of 30 episodes' actions under load.
            wait_until(lambda: counter.recording('/action', len(recorders)), 60.0,
                       lambda s: rclpy.spin_once(counter, timeout_sec=s), group,
                       'both recorders writing actions')
            start = len(counter.ends)
            wait_until(lambda: len(counter.ends) >= start + 30, 120.0,
                       lambda s: rclpy.spin_once(counter, timeout_sec=s), group, '30 episodes')
            policy.stop()
            sim.stop()
            for recorder in recorders:
                recorder.proc.send_signal(signal.SIGINT)
                assert recorder.proc.wait(30) == 0
            counter.destroy_node()
    finally:
        rclpy.try_shutdown()
    read = {}
    for storage in bag_topics.STORAGES:
        meta = yaml.safe_load((tmp_path / storage / 'metadata.yaml').read_text())
        info = meta['rosbag2_bagfile_information']
        assert info['version'] == 9 and info['storage_identifier'] == storage
        topics = {t['topic_metadata']['name']: t['topic_metadata']
                  for t in info['topics_with_message_count']}
        assert set(topics) == {'/observation', '/action', '/goal', '/episode_end'}
        assert topics['/observation']['type_description_hash'].startswith('RIHS01_')
        assert 'transient_local' in str(topics['/goal']['offered_qos_profiles']).lower()
        read[storage] = bag_reader.episodes_from_bags([tmp_path / storage], SPEC)
    (mcap_eps, mcap_rep, mcap_asm), (sql_eps, sql_rep, sql_asm) = read['mcap'], read['sqlite3']
    assert mcap_rep[0].dropped == 0 and sql_rep[0].dropped == 0
    # A recorder may join a little late (DDS discovery), never lose what follows.
    assert mcap_asm[0].get('lost_transitions', 0) == 0 == sql_asm[0].get('lost_transitions', 0)
    assert len(mcap_eps) >= 20 and len(sql_eps) >= 20
    # Both recorders saw the same messages: the same episodes, exactly.
    by_stamp = {e.end_stamp: e for e in sql_eps if e.complete}
    common = [e for e in mcap_eps if e.complete and e.end_stamp in by_stamp]
    assert len(common) >= 18
    for episode in common:
        twin = by_stamp[episode.end_stamp]
        np.testing.assert_array_equal(episode.states, twin.states)
        np.testing.assert_array_equal(episode.actions, twin.actions)
    proc = _train([tmp_path / 'mcap', tmp_path / 'sqlite3'], tmp_path / 'run', '--updates', '5')
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.splitlines()[-1])
    assert summary['episodes'] == len(mcap_eps) + len(sql_eps) and summary['updates'] == 5


def _independent_bag(path, storage):
    """Write a bag the way another program might: rosbags only, no labels, extra topics."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys.stores.ros2_jazzy import (builtin_interfaces__msg__Time as Time,
                                                   diagnostic_msgs__msg__DiagnosticArray as DA,
                                                   diagnostic_msgs__msg__DiagnosticStatus as DS,
                                                   diagnostic_msgs__msg__KeyValue as KV,
                                                   sensor_msgs__msg__JointState as JS,
                                                   std_msgs__msg__Header as Header,
                                                   std_msgs__msg__String as Str)
    store = bag_topics.typestore()
    rng = np.random.default_rng(4)
    episodes = [(rng.normal(size=(n + 1, 10)), rng.uniform(-1, 1, (n, 4))) for n in (30, 12, 50)]
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {name: writer.add_connection(f'/arm{name}', msgtype, typestore=store)
                 for name, msgtype in (('/observation', 'sensor_msgs/msg/JointState'),
                                       ('/action', 'sensor_msgs/msg/JointState'),
                                       ('/episode_end', 'diagnostic_msgs/msg/DiagnosticArray'),
                                       ('/log', 'std_msgs/msg/String'))}

        def header(ns):
            return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id='')

        def put(name, log_time, msg, msgtype):
            writer.write(conns[name], log_time, store.serialize_cdr(msg, msgtype))
        stamp = 10**12  # wall-clock-like stamps, 25 ms apart, receive times slightly later
        for states, actions in episodes:
            for t, state in enumerate(states):
                put('/observation', stamp + 1000, JS(header=header(stamp), name=[],
                                                     position=state, velocity=np.zeros(0),
                                                     effort=np.zeros(0)),
                    'sensor_msgs/msg/JointState')
                if t < len(actions):
                    put('/action', stamp + 2000, JS(header=header(stamp), name=[],
                                                    position=actions[t], velocity=np.zeros(0),
                                                    effort=np.zeros(0)),
                        'sensor_msgs/msg/JointState')
                    put('/log', stamp + 3000, Str(data='tick'), 'std_msgs/msg/String')
                    stamp += 25_000_000
            put('/episode_end', stamp + 4000, DA(header=header(stamp), status=[DS(
                level=0, name='episode', message='', hardware_id='',
                values=[KV(key='steps', value=str(len(actions)))])]),
                'diagnostic_msgs/msg/DiagnosticArray')
            stamp += 25_000_000
    return episodes


@pytest.mark.parametrize('storage', bag_topics.STORAGES)
def test_a_bag_written_independently_with_rosbags_trains(tmp_path, storage):
    expected = _independent_bag(tmp_path / 'bag', storage)
    episodes, reports, assembled = bag_reader.episodes_from_bags([tmp_path / 'bag'], SPEC)
    assert len(episodes) == 3 and reports[0].dropped == 0
    assert assembled[0]['source'].endswith(':/arm')
    for episode, (states, actions) in zip(episodes, expected):
        np.testing.assert_array_equal(episode.states, states)
        np.testing.assert_array_equal(episode.actions, actions)
    proc = _train([tmp_path / 'bag'], tmp_path / 'run', '--quiet')  # the ratio: 1 per step
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.splitlines()[-1])['updates'] == 92 - 50


def test_a_bag_without_a_needed_topic_is_refused_naming_it(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    store = bag_topics.typestore()
    with Writer(tmp_path / 'bag', version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for ns in ('/robot_0', '/robot_1'):
            for kind in ('observation', 'action', 'episode_end'):
                if (ns, kind) != ('/robot_1', 'episode_end'):
                    writer.add_connection(f'{ns}/{kind}', bag_topics.TOPIC_TYPES[kind],
                                          typestore=store)
    proc = _train([tmp_path / 'bag'], tmp_path / 'run')
    assert proc.returncode == 2
    assert ('missing the topics the learner needs: /robot_1/episode_end '
            '(diagnostic_msgs/msg/DiagnosticArray)') in proc.stderr
    with pytest.raises(bag_topics.BagError, match=r'/observation .*/action .*/episode_end'):
        bag_topics.check_topics({'/camera/image_raw': 'sensor_msgs/msg/Image'}, 'bag')
    with pytest.raises(bag_topics.BagError, match='/action is std_msgs/msg/String'):
        bag_topics.check_topics({'/observation': 'sensor_msgs/msg/JointState',
                                 '/action': 'std_msgs/msg/String',
                                 '/episode_end': 'diagnostic_msgs/msg/DiagnosticArray'}, 'bag')


@pytest.fixture(scope='module')
def rollouts():
    return bag_fixtures.random_rollouts('fetch_reach', 1500, seed=8)


def _original(tmp_path, rollouts, storage):
    bag = tmp_path / f'{storage}_intact'
    bag_fixtures.write_rollout_bag(bag, SPEC, rollouts, storage)
    episodes, reports, _ = bag_reader.episodes_from_bags([bag], SPEC)
    assert reports[0].dropped == 0 and len(episodes) == 30
    return bag, {e.first_stamp: e for e in episodes}, reports[0].read


def _exact(episode, originals):
    """Return True when an episode is a run of consecutive steps of an original episode."""
    for original in originals.values():
        if original.first_stamp <= episode.first_stamp <= original.end_stamp:
            rows = np.flatnonzero((original.states == episode.states[0]).all(1))
            if not len(rows):
                return False
            i, n = rows[0], episode.steps
            return (np.array_equal(original.states[i:i + n + 1], episode.states)
                    and np.array_equal(original.actions[i:i + n], episode.actions))
    return False


@pytest.mark.parametrize('storage', bag_topics.STORAGES)
def test_a_truncated_bag_trains_on_what_is_readable(tmp_path, rollouts, storage):
    bag, originals, total = _original(tmp_path, rollouts, storage)
    cut = tmp_path / f'{storage}_cut'
    shutil.copytree(bag, cut)
    data = _storage_file(cut).read_bytes()
    _storage_file(cut).write_bytes(data[:int(len(data) * 0.55)])
    episodes, reports, assembled = bag_reader.episodes_from_bags([cut], SPEC)
    report = reports[0]
    assert report.recovered and report.expected == total
    assert 0 < report.dropped < total and report.read + report.dropped == total
    assert any('truncated' in reason for reason in report.reasons), report.reasons
    assert 8 <= len(episodes) < 30
    assert all(_exact(e, originals) for e in episodes)
    proc = _train([cut], tmp_path / 'run')
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.splitlines()[-1])
    assert summary['dropped_messages'] == report.dropped
    assert f'{report.dropped} dropped' in proc.stderr and 'truncated' in proc.stderr


@pytest.mark.parametrize('storage', bag_topics.STORAGES)
def test_a_corrupt_bag_trains_on_what_is_readable_and_says_why(tmp_path, rollouts, storage):
    bag, originals, total = _original(tmp_path, rollouts, storage)
    bad = tmp_path / f'{storage}_bad'
    shutil.copytree(bag, bad)
    data = bytearray(_storage_file(bad).read_bytes())
    rng = np.random.default_rng(0)
    for start in (len(data) // 3, 2 * len(data) // 3):
        data[start:start + 4096] = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    _storage_file(bad).write_bytes(bytes(data))
    episodes, reports, _ = bag_reader.episodes_from_bags([bad], SPEC)
    report = reports[0]
    assert 0 < report.dropped < total // 5 and report.reasons, report.summary()
    assert len(episodes) >= 20
    exact = sum(_exact(e, originals) for e in episodes)
    assert exact >= len(episodes) - 2  # a message hit only in its values can still decode
    assert _train([bad], tmp_path / 'run').returncode == 0


def test_a_killed_recorder_bag_without_metadata_is_read(tmp_path, rollouts):
    bag, originals, total = _original(tmp_path, rollouts, 'mcap')
    (bag / 'metadata.yaml').unlink()
    episodes, reports, _ = bag_reader.episodes_from_bags([bag], SPEC)
    assert len(episodes) == 30 and reports[0].read == total and reports[0].expected is None
    assert 'no metadata.yaml' in reports[0].summary()
