"""
Garbage on every subscribed topic of every node: a seeded, short run of ``dnce bench fuzz``.

The full run (``dnce bench fuzz``: 10 000 messages per topic, vectors up to 10^6 values) is a
benchmark; this one sends a few hundred per topic, up to 20 000 values, and asserts what the
full run reports: no node dies, and each still does its job afterwards.
"""
import pytest

from dnce_ros.bench.fuzz import run_fuzz

pytestmark = pytest.mark.dds


def test_every_node_survives_generated_garbage_on_every_topic_and_still_works(tmp_path):
    result = run_fuzz(messages=150, max_len=20_000, seed=7, log_dir=tmp_path)
    assert result['crashes'] == 0, result
    assert result['works_after'] == {'policy_node': True, 'sim_bridge': True,
                                     'policy_node_image': True, 'learner_node': True}, result
    assert set(result['topics']) == {
        '/fuzz/goal', '/fuzz/observation', '/fuzz/action', '/fuzz/episode_end',
        '/fuzz/policy_update', '/fuzz/collect', '/fuzz/stop', '/fuzz_image/camera/image_raw',
        '/fuzz_image/goal_image', '/fuzz_image/observation', '/fuzz_image/goal'}
    # What was refused is counted, not silently dropped.
    counts = result['learner_counts']
    assert counts.get('bad_observations', 0) + counts.get('mislabelled_observations', 0) > 0


def test_megabyte_messages_leave_no_memory_behind_in_the_nodes(tmp_path):
    """
    60 observations of 10^6 values (8 MB each), in 3 bursts, at policy_node and learner_node.

    Without bounds the middleware keeps each reader's payload buffers at the largest size
    they held (measured for policy_node: 85 -> 230 MB after the first burst); with them
    (``wire.bound_message_memory``) what the messages took is given back once they are
    rejected, so each node ends near where it started.
    """
    import time

    import numpy as np
    import rclpy
    from sensor_msgs.msg import JointState

    from dnce_ros.bench.soak import process_sample
    from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
    from sim_bridge import wire

    env = ros_environment()
    rclpy.init()
    node = rclpy.create_node('memory_probe')
    pub = node.create_publisher(JointState, 'observation', wire.CONTROL_QOS)

    def spin(seconds):
        rclpy.spin_once(node, timeout_sec=seconds)
    try:
        with ProcessGroup() as group:
            nodes = [group.start('policy_node', {'task': 'fetch_reach'}, env=env,
                                 log_dir=tmp_path),
                     group.start('learner_node', {'out_dir': str(tmp_path / 'learner'),
                                                  'min_replay': 10**6, 'eval_every': 10**9,
                                                  'hidden': '[16, 16]'},
                                 env=env, log_dir=tmp_path)]
            wait_until(lambda: pub.get_subscription_count() >= 2, 180.0, spin, group,
                       'policy_node and learner_node to subscribe')
            settle = time.monotonic() + 3.0
            while time.monotonic() < settle:
                spin(0.1)
            before = [process_sample(c.proc.pid)['rss_kb'] / 1024 for c in nodes]
            big = JointState(name=['x'] * 10)
            big.position = np.random.default_rng(0).normal(size=10**6).tolist()
            after = []
            for burst in range(3):
                for i in range(20):
                    big.header.stamp = wire.time_from_seconds(1000 * burst + i + 1)
                    pub.publish(big)
                settle = time.monotonic() + 4.0
                while time.monotonic() < settle:
                    spin(0.1)
                group.check()
                after.append([process_sample(c.proc.pid)['rss_kb'] / 1024 for c in nodes])
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    for i, child in enumerate(nodes):
        growth = [round(a[i] - before[i], 1) for a in after]
        # 480 MB went through each node; one message is 8 MB.
        assert max(growth) < 25.0, (child.name, before[i], growth)


def test_the_memory_bounds_leave_a_users_own_middleware_settings_alone():
    from pathlib import Path

    from sim_bridge import wire
    env = {}
    wire.bound_message_memory(env)
    assert env['RMW_FASTRTPS_USE_QOS_FROM_XML'] == '1'
    assert Path(env['FASTRTPS_DEFAULT_PROFILES_FILE']).read_text().count(
        '<historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>') == 2  # readers and writers
    for own in ({'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/my_profile.xml'},
                {'RMW_FASTRTPS_USE_QOS_FROM_XML': '1'},
                {'RMW_FASTRTPS_PUBLICATION_MODE': 'ASYNCHRONOUS'},
                {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}):
        env = dict(own)
        wire.bound_message_memory(env)
        assert env == own
