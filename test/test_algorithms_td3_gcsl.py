"""The non-contrastive baselines of App. D.1 (Figs. 6-7): TD3 + HER and GCSL."""
import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from dnce_ros.control.policy import NumpyActor, load_actor
from sim_bridge.tasks import get_spec
from training import checkpoint, engine_checks, steps
from training.agent import Agent
from training.config import TrainConfig
from training.evaluation import evaluate
from training.networks import InputNormalizer, TanhGaussianActor
from training.replay import EpisodeReplay
from training.trainer import train

pytestmark = pytest.mark.usefixtures('one_torch_thread')

SPEC = get_spec('fetch_reach')


def small_config(algo, **overrides):
    values = dict(algo=algo, batch_size=256, hidden=(32, 32), learning_rate=1e-3,
                  min_replay=100, replay_capacity=10_000)
    values.update(overrides)
    config = TrainConfig(**values)
    config.validate()
    return config


def slow_walk_replay(episodes=300, steps=50, seed=0):
    """Fetch-reach-like episodes whose gripper moves ~1 cm a step, so goals get reached."""
    rng = np.random.default_rng(seed)
    replay = EpisodeReplay(SPEC.state_dim, SPEC.action_dim, episodes * (steps + 1))
    for _ in range(episodes):
        states = np.cumsum(rng.normal(0, 0.01, (steps + 1, SPEC.state_dim)), 0) + 1.0
        replay.add_episode(states.astype(np.float32),
                           rng.uniform(-1, 1, (steps, SPEC.action_dim)).astype(np.float32))
    return replay


def test_her_relabels_80_percent_future_goals_and_rewards_by_the_success_rule():
    agent = Agent(SPEC, small_config('td3_her'), torch.device('cpu'))
    batch = agent.sample_batch(slow_walk_replay(), np.random.default_rng(0))
    b = agent.relabel(batch)
    future = SPEC.goal_from_state(batch['future_state'])
    kept = np.all(b['goal'] == future, axis=1)
    # HER 'future' with k = 4: 0.8 of the goals (256 rows: 3 sigma is 0.075).
    assert 0.72 < kept.mean() < 0.88
    # The others are the previous row's future goal (another episode's).
    np.testing.assert_array_equal(b['goal'][~kept], np.roll(future, 1, axis=0)[~kept])
    # fetch_reach's success rule by hand: gripper xyz (state[0:3]) of s_{t+1} within 5 cm of
    # the goal's xyz (goal[0:3]).
    gap = batch['next_state'][:, :3] - b['goal'][:, :3]
    by_hand = np.sqrt((gap ** 2).sum(1)) < 0.05
    np.testing.assert_array_equal(b['reward'], by_hand.astype(np.float32))
    assert b['reward'].dtype == np.float32 and 0 < by_hand.mean() < 1
    # A kept goal one step ahead is s_{t+1} itself: always reached.
    assert b['reward'][kept & (batch['offset'] == 1)].min() == 1.0
    # Future goals come uniformly from the rest of the episode (HER 'future'), not geometric.
    assert agent.algo.hindsight == 'uniform'


class StubTargetActor:
    """A target policy whose mode is known: 0.9 (near the box edge) and 0 per row."""

    def mode(self, obs):
        return torch.tensor([0.9, 0.0, -0.3, 0.5]).expand(obs.shape[0], 4)


class StubTargetTwins:
    """Target twins with known values: the smaller twin alternates between rows."""

    def __call__(self, state, action, goal):
        self.action = action.clone()
        rows = torch.arange(state.shape[0], dtype=torch.float32)
        return torch.stack([rows % 2 * 10 + 1.0, 3.0 + 0 * rows], -1)  # (1, 3), (11, 3)


def test_td3_target_uses_the_smaller_target_twin_at_the_smoothed_target_action():
    gamma = 0.9
    # Its own noise stream: with the global one the draw depended on the tests run before,
    # and about one draw in 25 put no row of the 256 beyond the 0.5 clip.
    agent = Agent(SPEC, small_config('td3_her', gamma=gamma), torch.device('cpu'),
                  torch.Generator().manual_seed(3))
    agent.target_actor, agent.target_critic = StubTargetActor(), StubTargetTwins()
    b = agent.to_tensors(agent.relabel(agent.sample_batch(slow_walk_replay(),
                                                          np.random.default_rng(1))))
    target, next_action = steps.td3_target(agent, b)
    # min(Q1', Q2') is 1 on even rows and 3 on odd rows: y = r + 0.9 * min.
    smaller = np.where(np.arange(256) % 2 == 0, 1.0, 3.0)
    np.testing.assert_allclose(target.numpy(), b['reward'].numpy() + gamma * smaller, rtol=1e-6)
    # The critic was asked about the smoothed action: the mode plus N(0, 0.2^2) noise clipped
    # to +-0.5, then clipped to the action box.
    np.testing.assert_array_equal(agent.target_critic.action.numpy(), next_action.numpy())
    shift = next_action.numpy() - np.array([0.9, 0.0, -0.3, 0.5])
    assert np.abs(shift).max() <= 0.5 + 1e-6 and np.abs(next_action.numpy()).max() <= 1.0
    assert np.isclose(np.abs(shift[:, 1]).max(), 0.5)  # some noise hit the +-0.5 clip
    assert np.isclose(next_action.numpy()[:, 0].max(), 1.0)  # 0.9 + noise clipped to 1
    # Unclipped coordinate: a clipped N(0, 0.2^2), std 0.197 (256 rows: 3 sigma ~0.026).
    assert 0.17 < shift[:, 1].std() < 0.23 and abs(shift[:, 1].mean()) < 0.04


def test_td3_her_delays_the_actor_and_moves_both_targets_only_with_it():
    agent = Agent(SPEC, small_config('td3_her', batch_size=32, tau=0.5), torch.device('cpu'))
    batch = agent.sample_batch(slow_walk_replay(episodes=40), np.random.default_rng(2))

    def snapshot():
        return [torch.cat([p.flatten() for p in m.parameters()]).clone()
                for m in (agent.actor, agent.target_actor, agent.critic, agent.target_critic)]

    before = snapshot()
    first = agent.update(batch)  # update 1: critic only
    after = snapshot()
    assert torch.equal(after[0], before[0]) and torch.equal(after[1], before[1])
    assert not torch.equal(after[2], before[2]) and torch.equal(after[3], before[3])
    assert 'actor_loss' not in first and np.isfinite(first['critic_loss'])
    second = agent.update(batch)  # update 2: critic, actor, then both EMA targets
    final = snapshot()
    assert not torch.equal(final[0], after[0]) and not torch.equal(final[1], after[1])
    assert not torch.equal(final[3], after[3])
    torch.testing.assert_close(final[1], 0.5 * after[1] + 0.5 * final[0])  # tau = 0.5
    assert {'critic_loss', 'actor_loss', 'actor_grad_norm'} <= set(second)
    assert set(agent.update(batch)) == set(second)  # update 3 reports the last actor step


def test_td3_exploration_is_random_first_then_the_mode_plus_noise_or_a_random_action():
    agent = Agent(SPEC, small_config('td3_her'), torch.device('cpu'))
    obs = np.zeros((2000, SPEC.obs_dim), dtype=np.float32)
    first = agent.act(obs, deterministic=False)  # before any update: uniform on the box
    assert 0.5 < first.std(0).min() and np.abs(first).max() <= 1.0
    agent.updates = 1
    mode = agent.act(obs, deterministic=True)
    noisy = agent.act(obs, deterministic=False)
    assert np.abs(noisy).max() <= 1.0
    # 70 % of the rows are the mode plus N(0, 0.1^2): within 0.3 (3 sigma) in all four
    # coordinates with probability 0.9973^4. The other 30 % (HER's random_eps) are uniform
    # on the box, within 0.3 of the mode with the probability prod_j |[m_j -+ 0.3] & [-1, 1]|/2.
    near = np.abs(noisy - mode).max(1) < 0.3
    m = mode[0]
    uniform_near = np.prod((np.minimum(m + 0.3, 1) - np.maximum(m - 0.3, -1)) / 2)
    expected = 0.7 * 0.9973 ** 4 + 0.3 * uniform_near
    assert abs(near.mean() - expected) < 0.04   # 2000 rows: 4 sigma is 0.04
    # The near rows are the Gaussian's (3-sigma truncated: std 0.099).
    assert 0.085 < (noisy - mode)[near].std(0).min() and (noisy - mode)[near].std(0).max() < 0.11
    # The far rows are uniform on the box: their mean is near 0 whatever the mode.
    assert np.abs(noisy[~near].mean(0)).max() < 0.15


def test_her_normaliser_keeps_the_running_mean_and_variance_and_clips_by_hand():
    norm = InputNormalizer(3)
    rng = np.random.default_rng(4)
    chunks = [rng.normal([1.0, -2.0, 0.0], [0.5, 3.0, 0.0], size=(n, 3)) for n in (5, 1, 40)]
    for chunk in chunks:
        norm.update(torch.as_tensor(chunk, dtype=torch.float32))
    seen = np.concatenate(chunks).astype(np.float32).astype(np.float64)
    assert norm.count.item() == 46
    np.testing.assert_allclose(norm.mean.numpy(), seen.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(norm.var.numpy(), seen.var(0), rtol=1e-9, atol=1e-12)
    x = torch.tensor([[1.0, 40.0, 0.02]])
    got = norm(x)[0].numpy()
    # Coordinate 0: (1 - mean) / std; 1: far beyond 5 std, clipped; 2: constant 0, so std is
    # floored at 0.01 and 0.02 maps to 2.
    assert got[0] == pytest.approx((1 - seen[:, 0].mean()) / seen[:, 0].std(), rel=1e-5)
    assert got[1] == 5.0 and got[2] == pytest.approx(2.0, rel=1e-5)
    assert [name for name, _ in norm.named_parameters()] == []   # no optimiser, no EMA


def test_td3_her_fits_one_normaliser_to_its_batches_for_all_four_networks():
    agent = Agent(SPEC, small_config('td3_her', batch_size=32), torch.device('cpu'))
    replay = slow_walk_replay(episodes=40)
    rng = np.random.default_rng(5)
    rows = []
    for _ in range(3):
        batch = agent.sample_batch(replay, rng)
        state = agent.rng_state()
        relabelled = agent.relabel(batch)       # the goals update() will draw
        agent.set_rng_state(state)
        rows.append(np.concatenate([relabelled['state'], relabelled['goal']], 1))
        agent.update(batch)
    seen = np.concatenate(rows).astype(np.float32).astype(np.float64)
    norm = agent.actor.input_norm
    np.testing.assert_allclose(norm.mean.numpy(), seen.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(norm.var.numpy(), seen.var(0), rtol=1e-7, atol=1e-12)
    for other in (agent.critic, agent.target_critic, agent.target_actor):
        torch.testing.assert_close(other.input_norm.mean, norm.mean)
        torch.testing.assert_close(other.input_norm.var, norm.var)
    # The critic reads normalised [state, goal]: shifting the raw inputs by the running mean
    # in units of std gives the same values as feeding the normalised inputs to its MLPs.
    obs = torch.as_tensor(seen[:4], dtype=torch.float32)
    action = torch.zeros(4, SPEC.action_dim)
    with torch.no_grad():
        direct = agent.critic.q1(torch.cat([norm(obs), action], -1))[:, 0]
        state, goal = obs.split(SPEC.state_dim, dim=1)
        torch.testing.assert_close(agent.critic.q1_value(state, action, goal), direct)
    assert not hasattr(Agent(SPEC, small_config('dnce'), torch.device('cpu')).actor,
                       'input_norm')


def test_gcsl_has_no_critic_and_fits_the_actions_of_its_hindsight_goals():
    agent = Agent(SPEC, small_config('gcsl', batch_size=64), torch.device('cpu'))
    assert agent.critic is None and agent.target_critic is None
    assert set(agent.modules_to_save()) == {'actor'} and set(agent.optimizers()) == {'actor'}
    batch = agent.sample_batch(slow_walk_replay(episodes=80), np.random.default_rng(3))
    b = agent.relabel(batch)
    np.testing.assert_array_equal(b['goal'], SPEC.goal_from_state(batch['future_state']))
    history = [agent.update(batch) for _ in range(30)]
    assert history[-1]['actor_loss'] < history[0]['actor_loss']
    assert {'actor_loss', 'actor_grad_norm', 'entropy'} == set(history[-1])


def test_td3_her_is_refused_for_image_tasks_and_gcsl_trains_on_images():
    with pytest.raises(ValueError, match='image task'):
        TrainConfig(algo='td3_her', task='fetch_reach_image').validate()
    image = get_spec('fetch_reach_image')
    with pytest.raises(ValueError, match='state tasks only'):
        Agent(image, small_config('td3_her'), torch.device('cpu'))
    # GCSL needs no positions: its goals are future frames, its actor the Atari-CNN one.
    config = small_config('gcsl', task='fetch_reach_image', batch_size=8)
    agent = Agent(image, config, torch.device('cpu'))
    assert agent.log_alpha is None and 'cnn.convs.0.weight' in agent.actor.state_dict()
    rng = np.random.default_rng(0)
    replay = EpisodeReplay(image.state_dim, 4, 12 * 11, np.uint8)
    for _ in range(12):
        replay.add_episode(rng.integers(0, 256, (11, image.state_dim), dtype=np.uint8),
                           rng.uniform(-1, 1, (10, 4)).astype(np.float32))
    metrics = agent.update(agent.sample_batch(replay, rng))
    assert np.isfinite(metrics['actor_loss'])


def _numpy_actor_is_the_checkpoints_mode(path, hidden):
    actor = load_actor(path, SPEC, 'cpu')
    assert isinstance(actor, NumpyActor)
    tensors = checkpoint.read(path)[0]
    torch_actor = TanhGaussianActor(SPEC.obs_dim, SPEC.action_dim, hidden,
                                    normalize_input='actor.input_norm.mean' in tensors)
    checkpoint.load_into(tensors, {'actor': torch_actor})
    # Around the states the run saw, and far out (beyond the normaliser's clip).
    rng = np.random.default_rng(0)
    obs = np.concatenate([rng.normal(1.0, 0.1, size=(4, SPEC.obs_dim)),
                          rng.normal(0.0, 30.0, size=(4, SPEC.obs_dim))]).astype(np.float32)
    with torch.no_grad():
        expected = torch_actor.mode(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(actor(obs, deterministic=True), expected, atol=1e-5)


TINY = dict(task='fetch_reach', total_env_steps=400, min_replay=200, eval_every=200,
            eval_episodes=2, num_envs=2, batch_size=16, hidden=(32, 32), replay_capacity=5000)


@pytest.mark.parametrize('algo', ['td3_her', 'gcsl'])
def test_train_end_to_end_writes_a_checkpoint_the_numpy_actor_loads_and_resumes(algo,
                                                                                tmp_path):
    summary = train(TrainConfig(algo=algo, **TINY), tmp_path, progress=False)
    assert summary['algo'] == algo and summary['updates'] == 202
    tensors, meta = checkpoint.read(tmp_path / 'checkpoint.safetensors')
    assert meta['config']['algo'] == algo
    prefixes = {k.split('.')[0] for k in tensors}
    assert prefixes == ({'actor', 'critic', 'target_actor', 'target_critic', 'optim'}
                        if algo == 'td3_her' else {'actor', 'optim'})
    # TD3 + HER's normaliser statistics travel in the checkpoint: fitted, and one for all.
    norms = sorted(k for k in tensors if '.input_norm.' in k)
    if algo == 'td3_her':
        assert tensors['actor.input_norm.count'].item() == 202 * 16   # rows of every update
        for net in ('critic', 'target_actor', 'target_critic'):
            for stat in ('count', 'mean', 'var'):
                torch.testing.assert_close(tensors[f'{net}.input_norm.{stat}'],
                                           tensors[f'actor.input_norm.{stat}'])
    else:
        assert norms == []
    _numpy_actor_is_the_checkpoints_mode(tmp_path / 'checkpoint.safetensors', (32, 32))
    # --resume reads every module back (target networks included) and trains on.
    resumed = train(TrainConfig(algo=algo, **{**TINY, 'total_env_steps': 600}), tmp_path,
                    resume=True, progress=False)
    assert resumed['env_steps'] == 600 and resumed['updates'] == 402


def test_dnce_train_and_eval_on_the_command_line(tmp_path):
    out = tmp_path / 'run'
    train_cmd = [sys.executable, '-m', 'dnce_ros.cli.main', 'train', '--task', 'fetch_reach',
                 '--algo', 'td3_her', '--steps', '200', '--min-replay', '100', '--eval-every',
                 '200', '--eval-episodes', '1', '--num-envs', '2', '--batch-size', '16',
                 '--hidden', '32', '32', '--out', str(out)]
    proc = subprocess.run(train_cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run([sys.executable, '-m', 'dnce_ros.cli.main', 'eval', '--checkpoint',
                           str(out / 'checkpoint.safetensors'), '--episodes', '2'],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])['episodes'] == 2


@pytest.mark.parametrize('algo', ['td3_her', 'gcsl'])
def test_seed_batching_names_why_it_does_not_batch_them(algo):
    reason = engine_checks.unsupported_reason(small_config(algo), SPEC)
    assert reason is not None and algo in reason and 'batched: dnce, dnce_tc' in reason


def test_gcsl_learns_to_reach_on_fetch_reach_in_seconds(tmp_path):
    """3000 env steps (1250 updates, ~10 s): from no success to a clear share of goals."""
    config = TrainConfig(task='fetch_reach', algo='gcsl', seed=0, total_env_steps=3000,
                         min_replay=500, eval_every=3000, eval_episodes=20, num_envs=2,
                         batch_size=64, hidden=(64, 64), replay_capacity=20_000,
                         learning_rate=1e-3, updates_per_env_step=0.5)
    torch.manual_seed(0)
    untrained = Agent(SPEC, config, torch.device('cpu'))
    from sim_bridge import tasks
    env = tasks.make('fetch_reach')
    # The same 20 evaluation episodes (seeds) as the trainer's.
    before = evaluate(env, lambda o: untrained.act(o, True), 20, seed=10_000_019)
    summary = train(config, tmp_path, progress=False)
    assert before['success'] <= 0.05
    assert summary['final_success'] >= 0.25, summary


def test_td3_her_learns_to_reach_and_settle_on_fetch_reach(tmp_path):
    """
    4000 env steps of TD3 + HER with HER's normaliser, (64, 64) nets: every goal reached.

    Without the normaliser and action penalty the same run reached 0.07 of 100 goals at 1e4
    steps, its arm in a corner 1.1 m away (docs/EXPERIMENTS.md, Fig. 6 row).
    """
    config = TrainConfig(task='fetch_reach', algo='td3_her', seed=0, total_env_steps=4000,
                         min_replay=1000, eval_every=4000, eval_episodes=20,
                         hidden=(64, 64), replay_capacity=20_000)
    summary = train(config, tmp_path, progress=False)
    assert summary['final_success'] >= 0.8, summary
    row = list(csv.DictReader(open(tmp_path / 'progress.csv')))[-1]
    assert float(row['eval_final_distance']) < 0.05   # it stays at the goal, not past it


NORMALISED = {'mc_regression_norm': 'mc_regression',
              'distance_classifier_norm': 'distance_classifier'}


@pytest.mark.parametrize('algo', NORMALISED)
def test_a_norm_algo_puts_one_normaliser_in_front_of_actor_and_critic(algo):
    agent = Agent(SPEC, small_config(algo, batch_size=32), torch.device('cpu'))
    replay = slow_walk_replay(episodes=40)
    rng = np.random.default_rng(5)
    for _ in range(3):
        agent.update(agent.sample_batch(replay, rng))
    norm, critic = agent.actor.input_norm, agent.critic
    assert norm.count > 0
    torch.testing.assert_close(critic.input_norm.mean, norm.mean)
    torch.testing.assert_close(critic.input_norm.var, norm.var)
    rows = torch.as_tensor(np.random.default_rng(1).normal(1.0, 0.05, (4, 2 * SPEC.state_dim)),
                           dtype=torch.float32)
    state, goal = rows.split(SPEC.state_dim, dim=1)
    action = torch.zeros(4, SPEC.action_dim)
    normalised = norm(rows)
    # The encoders read the normalised halves, each with its own coordinates' statistics.
    with torch.no_grad():
        sa = critic.sa_encoder(torch.cat([normalised[:, :SPEC.state_dim], action], -1))
        g = critic.g_encoder(normalised[:, SPEC.state_dim:])
        sa_repr, g_repr = critic.encode(state, action, goal)
    torch.testing.assert_close(sa_repr.reshape(4, -1), sa)
    torch.testing.assert_close(g_repr.reshape(4, -1), g)
    # Without it, the same algorithm reads raw inputs, as Table 1 has it.
    assert not hasattr(Agent(SPEC, small_config(NORMALISED[algo]),
                             torch.device('cpu')).critic, 'input_norm')


@pytest.mark.parametrize('algo', NORMALISED)
def test_a_norm_algo_is_refused_for_image_tasks(algo):
    with pytest.raises(ValueError, match='normalises state vectors'):
        Agent(get_spec('fetch_reach_image'), small_config(algo, task='fetch_reach_image'),
              torch.device('cpu'))
