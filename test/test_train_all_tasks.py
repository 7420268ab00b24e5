"""
``dnce train`` runs on every task of the paper: real updates, an evaluation, a usable actor.

Tiny networks and a few hundred steps: this checks the wiring (env -> replay -> updates ->
evaluation -> checkpoint -> the actor policy_node loads), not learning.
"""
import contextlib
import csv
import io
import json
import math

import numpy as np
import pytest

from dnce_ros.cli.main import main as dnce_main
from dnce_ros.control.policy import GoalReachingPolicy, load_actor
from sim_bridge import tasks

STATE_TASKS = [t for t in tasks.TASKS if not tasks.get_spec(t).is_image]
IMAGE_TASKS = [t for t in tasks.TASKS if tasks.get_spec(t).is_image]
TINY = 'hidden: [32, 32]\nrepr_dim: 16\nbins: 5\nreplay_capacity: 2000\n'


pytestmark = pytest.mark.usefixtures('one_torch_thread')


def _train(tmp_path, task, steps, min_replay, batch_size):
    config = tmp_path / 'tiny.yaml'
    config.write_text(TINY)
    out = tmp_path / 'run'
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = dnce_main(['train', '--task', task, '--algo', 'dnce', '--steps', str(steps),
                       '--min-replay', str(min_replay), '--batch-size', str(batch_size),
                        '--eval-every', str(steps), '--eval-episodes', '1', '--num-envs', '1',
                        '--config', str(config), '--out', str(out), '--quiet',
                        '--device', 'cpu'])
    assert rc == 0, stdout.getvalue()
    return json.loads(stdout.getvalue().strip().splitlines()[-1]), out


def _check_run(task, summary, out, steps):
    spec = tasks.get_spec(task)
    assert summary['task'] == task and summary['algo'] == 'dnce'
    assert summary['env_steps'] == steps
    assert summary['updates'] > 0
    with open(out / 'progress.csv') as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and 0.0 <= float(rows[0]['eval_success']) <= 1.0
    assert math.isfinite(float(rows[0]['critic_loss']))
    # The checkpoint is one policy_node can serve.
    policy = GoalReachingPolicy(spec, load_actor(out / 'checkpoint.safetensors', spec, 'cpu'))
    env = tasks.make(task)
    obs, _ = env.reset(seed=0)
    policy.set_goal_position(env.goal_position)
    if spec.is_image:
        policy.set_goal_image(env.goal_image)
        state = obs[..., :spec.image_shape[-1]]
    else:
        state = env.state_vector()
    action = policy.act(state)
    env.close()
    assert action.shape == (spec.action_dim,) and np.all(np.abs(action) <= 1.0)


@pytest.mark.parametrize('task', STATE_TASKS)
def test_dnce_trains_and_evaluates_on_each_state_task(task, tmp_path):
    summary, out = _train(tmp_path, task, steps=300, min_replay=100, batch_size=16)
    _check_run(task, summary, out, 300)


@pytest.mark.parametrize('task', IMAGE_TASKS)
def test_dnce_trains_and_evaluates_on_each_image_task(task, tmp_path):
    # One episode (50 steps for Fetch, 150 for Sawyer) must be stored before updates start.
    summary, out = _train(tmp_path, task, steps=200, min_replay=50, batch_size=8)
    _check_run(task, summary, out, 200)
