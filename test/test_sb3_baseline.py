"""SB3 SAC + HER through the task registry: the same relabelling, success rule and evaluation."""
import csv
import json

import numpy as np
import pytest

from dnce_ros.cli.main import main as dnce_main
from sim_bridge import tasks
from training.sb3_her import HerGoalEnv, train_sac_her


@pytest.mark.parametrize('task, point', [('fetch_push', slice(3, 6)),
                                         ('sawyer_bin', slice(4, 7)),
                                         ('maze2d_stochastic', slice(0, 2))])
def test_the_goal_env_is_the_native_fetch_goal_env(task, point):
    # As gymnasium-robotics' FetchPush: achieved = the block's position, desired = the target.
    env = HerGoalEnv(task)
    obs, _ = env.task.reset(seed=0)
    d = env.as_dict(obs)
    spec = tasks.get_spec(task)
    assert np.array_equal(d['observation'], obs[:spec.state_dim])
    assert np.array_equal(d['achieved_goal'], obs[point])
    assert np.allclose(d['desired_goal'], env.task.goal_position[:spec.position_dims])
    assert env.observation_space['desired_goal'].shape == (spec.position_dims,)


def test_the_reward_is_the_success_rule_by_hand():
    env = HerGoalEnv('fetch_reach')
    goal = np.array([1.0, 1.0, 1.0])
    achieved = np.array([[1.0, 1.0, 1.049], [1.0, 1.0, 1.05], [1.03, 1.04, 1.0]])
    # 0.049 < 0.05: reached; 0.05: not (success is strictly closer); 0.05 exactly: not.
    assert env.compute_reward(achieved, np.broadcast_to(goal, achieved.shape), {}).tolist() \
        == [0.0, -1.0, -1.0]


def test_a_short_run_updates_and_writes_dnce_trains_columns(tmp_path):
    summary = train_sac_her('fetch_reach', 200, 0, tmp_path, eval_every=100, eval_episodes=1,
                            threads=1, learning_starts=100, batch_size=16, net_arch=[16, 16])
    rows = list(csv.DictReader(open(tmp_path / 'progress.csv')))
    assert [int(r['env_steps']) for r in rows] == [100, 200]
    assert summary['updates'] >= int(rows[-1]['updates']) > 0
    assert json.loads((tmp_path / 'summary.json').read_text())['algo'] == 'sb3_sac_her'
    assert not list(tmp_path.glob('*.zip')) and not list(tmp_path.glob('*.pkl'))


@pytest.mark.parametrize('argv, message', [
    (['--task', 'nope'], "unknown task 'nope'"),
    (['--seeds', '1', '1'], 'duplicates'),
    (['--task', 'toy_trap'], 'continuous actions'),
])
def test_bad_input_is_refused(argv, message, capsys, tmp_path):
    assert dnce_main(['baseline', 'sb3_sac_her', '--out', str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize('task', ['fetch_push', 'sawyer_push'])
def test_the_reward_agrees_with_the_envs_success_along_a_rollout(task):
    # Object goals (push) and offset goal slots (sawyer) must give the env's own verdict,
    # also a millimetre either side of the threshold.
    env = HerGoalEnv(task)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    radius = env.spec_.success_threshold
    verdicts = []
    for _ in range(20):
        env.step(rng.uniform(-1, 1, env.action_space.shape))
        point = env.task.goal_point_position()
        for gap in (0.0, radius - 1e-3, radius + 1e-3, 0.2):
            env.task.set_goal_position(point + [gap, 0.0, 0.0])
            d = env.as_dict(env.task.observation())
            reward = env.compute_reward(d['achieved_goal'], d['desired_goal'], {})
            verdicts.append((bool(reward == 0.0), env.task.is_success()))
    assert all(ours == theirs for ours, theirs in verdicts)
    assert [theirs for _, theirs in verdicts[:4]] == [True, True, False, False]
