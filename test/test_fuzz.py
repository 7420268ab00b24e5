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
