"""Policy inference: numpy path equals torch, checkpoints are checked, goals validated."""
import numpy as np
import pytest
import torch

from dnce_ros.control.policy import GoalReachingPolicy, NumpyActor, default_checkpoint, load_actor
from sim_bridge.tasks import TASKS, get_spec
from training import checkpoint
from training.networks import TanhGaussianActor

SPEC = get_spec('fetch_reach')


def _write_actor(path, obs_dim=SPEC.obs_dim, action_dim=SPEC.action_dim, task='fetch_reach'):
    torch.manual_seed(0)
    actor = TanhGaussianActor(obs_dim, action_dim, (32, 32))
    checkpoint.save(path, {'actor': actor}, {}, {'task': task, 'config': {'hidden': [32, 32]}})
    return actor


def test_numpy_actor_matches_torch_mode(tmp_path):
    actor = _write_actor(tmp_path / 'a.safetensors')
    obs = np.random.default_rng(1).normal(size=(5, SPEC.obs_dim)).astype(np.float32)
    numpy_actor = load_actor(tmp_path / 'a.safetensors', SPEC, 'cpu')
    assert isinstance(numpy_actor, NumpyActor)
    with torch.no_grad():
        expected = actor.mode(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(numpy_actor(obs, deterministic=True), expected, atol=1e-5)


def test_stochastic_numpy_actor_samples_around_the_mode(tmp_path):
    _write_actor(tmp_path / 'a.safetensors')
    actor = load_actor(tmp_path / 'a.safetensors', SPEC, 'cpu')
    obs = np.zeros((1, SPEC.obs_dim), dtype=np.float32)
    rng = np.random.default_rng(0)
    samples = np.concatenate([actor(obs, False, rng) for _ in range(200)])
    assert samples.std(0).min() > 1e-3
    assert np.all(np.abs(samples) <= 1.0)


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match='does not exist'):
        load_actor(tmp_path / 'nope.safetensors', SPEC)


def test_unreadable_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / 'bad.safetensors'
    bad.write_bytes(b'\x80\x04not a safetensors file')
    with pytest.raises(checkpoint.CheckpointError, match='not a readable safetensors file'):
        load_actor(bad, SPEC)


def test_checkpoint_of_another_task_is_refused(tmp_path):
    _write_actor(tmp_path / 'a.safetensors', task='fetch_push')
    with pytest.raises(checkpoint.CheckpointError, match="trained on task 'fetch_push'"):
        load_actor(tmp_path / 'a.safetensors', SPEC)


def test_checkpoint_with_wrong_sizes_is_refused(tmp_path):
    _write_actor(tmp_path / 'a.safetensors', obs_dim=12, task=None)
    with pytest.raises(checkpoint.CheckpointError, match='obs/action sizes 12/4'):
        load_actor(tmp_path / 'a.safetensors', SPEC)


@pytest.mark.parametrize('task', [t for t in TASKS if not get_spec(t).is_image])
def test_every_state_task_ships_a_checkpoint_for_policy_node(task):
    spec = get_spec(task)
    actor = load_actor(default_checkpoint(task), spec)  # refused if trained for another task
    action = actor(np.zeros((1, spec.obs_dim)), True)
    assert action.shape == (1, spec.action_dim) and np.all(np.isfinite(action))


def test_policy_keeps_previous_goal_when_a_bad_one_arrives(tmp_path):
    _write_actor(tmp_path / 'a.safetensors')
    policy = GoalReachingPolicy(SPEC, load_actor(tmp_path / 'a.safetensors', SPEC))
    with pytest.raises(RuntimeError, match='no goal'):
        policy.act(np.zeros(SPEC.state_dim))
    good = np.add(SPEC.goal_low, SPEC.goal_high) / 2
    policy.set_goal_position(good)
    before = policy.act(np.zeros(SPEC.state_dim))
    with pytest.raises(ValueError, match='outside the goal space'):
        policy.set_goal_position((9.0, 9.0, 9.0))
    with pytest.raises(ValueError, match='not finite'):
        policy.set_goal_position((np.nan, 0.7, 0.5))
    np.testing.assert_array_equal(policy.goal_position, good)
    np.testing.assert_array_equal(policy.act(np.zeros(SPEC.state_dim)), before)
