"""
What each experiment reads from a trained run: one function per measure, named in MEASURES.

Each takes (run directory, cell, config, experiment directory) and returns a flat dict of
numbers (``arrays`` holds lists the figures read); the runner writes it as the run's measures.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from training import calibration
from training.experiments import paths
from training.experiments.grid import Cell
from training.experiments.stats import EPISODES_OF_MEASURE


# -- loading a trained run -------------------------------------------------------------------
def load_agent(directory: Path, config):
    """Load the trained Agent of a run directory, on the CPU."""
    import torch

    from sim_bridge import tasks
    from training import checkpoint
    from training.agent import Agent
    tensors, _ = checkpoint.read(Path(directory) / 'checkpoint.safetensors')
    agent = Agent(tasks.get_spec(config.task), config, torch.device('cpu'))
    checkpoint.load_into(tensors, agent.modules_to_save())
    return agent


def critic_logits(agent, state, goal, action=None):
    """Diagonal critic outputs (N, h) for states, goal states and (by default) the actor's mode."""
    import torch
    spec = agent.spec
    with torch.no_grad():
        s = torch.as_tensor(np.asarray(state, dtype=np.float32))
        g = torch.as_tensor(np.asarray(spec.goal_from_state(np.asarray(goal)), dtype=np.float32))
        if action is None:
            action = agent.actor.mode(agent.policy_obs(s, g))
        a = torch.as_tensor(np.asarray(action, dtype=np.float32))
        critic = agent.critic
        return critic.diagonal_logits(*critic.encode(s, a, g)).numpy().astype(np.float64)


def evaluate(agent, task: str, episodes: int, seed: int = 77_000) -> dict:
    from sim_bridge import tasks
    from training import evaluation
    return evaluation.evaluate(tasks.make(task), lambda o: agent.act(o, deterministic=True),
                               episodes, seed)


# -- measures --------------------------------------------------------------------------------
PROP1_EPISODES = EPISODES_OF_MEASURE['prop1']


def measure_prop1(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Measure the action at state 1 toward goal 4, success (100 episodes) and exact regret."""
    from sim_bridge import tasks
    from training import quantities
    agent = load_agent(directory, config)
    env = tasks.make(config.task)
    obs, _ = env.reset(seed=0)
    action = int(np.argmax(agent.act(obs[None], deterministic=True)[0]))
    toy = env.unwrapped
    q = toy.optimal_q(toy.goal_state)[toy.start_state]
    p = dict(cell.variant).get('p', toy.p)
    return {'picks_a2': float(action == 1),
            'success': evaluate(agent, config.task, PROP1_EPISODES)['success'],
            'episodes': PROP1_EPISODES,
            'regret': float(q.max() - q[action]),
            'regret_a1_exact': quantities.trap_regret(p, config.gamma)}


def measure_prop2(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Learned d(1,2), d(2,6), d(1,6) and the triangle gap d(1,6) - d(1,2) - d(2,6)."""
    import torch

    from training import quantities
    agent = load_agent(directory, config)
    reachable = quantities.reachable_bins(config.bins, agent.spec.episode_steps)
    eye = np.eye(agent.spec.state_dim)
    pairs = {'d12': (0, 1), 'd26': (1, 5), 'd16': (0, 5)}
    starts = np.stack([eye[s] for s, _ in pairs.values()])
    goals = np.stack([eye[g] for _, g in pairs.values()])
    logits = critic_logits(agent, starts, goals)
    if cell.algo == 'mc_regression':
        d = logits[:, 0]
    else:   # Eq. 6 mean over the bins its episodes reach, the catch-all counted as h steps
        d = quantities.expected_distance(torch.as_tensor(logits), config.gamma,
                                         reachable).numpy()
    values = {name: float(v) for name, v in zip(pairs, d)}
    values['triangle_gap'] = values['d16'] - values['d12'] - values['d26']
    variant = dict(cell.variant)
    p = variant.get('p', 0.1)
    exact = (quantities.chain_mc_distances(p) if cell.algo == 'mc_regression'
             else quantities.chain_eq6_distances(p, config.gamma, config.bins,
                                                 first_visit=variant.get('end_at_goal', False),
                                                 reachable=reachable))
    values.update({f'{k}_exact': float(v) for k, v in exact.items()})
    values['triangle_gap_exact'] = exact['d16'] - exact['d12'] - exact['d26']
    return values


SUCCESS_EPISODES = EPISODES_OF_MEASURE['success']


def measure_success(directory: Path, cell: Cell, config, out: Path) -> dict:
    """
    Measure final success and steps to goal (50 episodes) and the training-time evaluations.

    ``last_evals`` (the last three) tell whether the curve has levelled off (the verdict rule).
    """
    agent = load_agent(directory, config)
    result = evaluate(agent, config.task, SUCCESS_EPISODES)
    progress = read_progress(directory)
    evals = [r['eval_success'] for r in progress if math.isfinite(r['eval_success'])]
    return {'success': result['success'], 'episodes': SUCCESS_EPISODES,
            'steps_to_goal': result['steps_to_goal'],
            'final_distance': result['final_distance'],
            'best_eval_success': max(evals), 'arrays': {'last_evals': evals[-3:]}}


def floors(task: str, episodes: int = SUCCESS_EPISODES, seed: int = 77_000) -> dict:
    """
    Measure the random actor and the do-nothing actor as ``measure_success`` measures runs.

    What no claim can be told apart from: success of uniform random actions and of zero
    actions (the first action for discrete tasks) over the same episodes and env seeds.
    """
    from sim_bridge import tasks
    from training import evaluation
    spec = tasks.get_spec(task)
    actors = {'random_actor': evaluation.random_actor(spec, seed),
              'do_nothing': evaluation.idle_actor(spec)}
    return {name: {**evaluation.evaluate(tasks.make(task), actor, episodes, seed),
                   'episodes': episodes}
            for name, actor in actors.items()}


def _policy_replay(agent, task: str, episodes: int, seed: int):
    """Rollouts of the (stochastic) policy in a replay buffer, as training collects them."""
    from sim_bridge import tasks
    from training.replay import EpisodeReplay
    env = tasks.make(task)
    spec = agent.spec
    replay = EpisodeReplay(spec.state_dim, spec.action_dim, episodes * (spec.episode_steps + 1))
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        states, actions, done = [spec.state_from_obs(obs)], [], False
        while not done:
            action = agent.act(obs[None], deterministic=False)[0]
            obs, _, terminated, truncated, _ = env.step(action)
            states.append(spec.state_from_obs(obs))
            actions.append(action)
            done = terminated or truncated
        replay.add_episode(np.array(states), np.array(actions))
    return replay


def _ratios(logits: np.ndarray) -> np.ndarray:
    # Eq. 6 is invariant to a per-row factor: subtract the row max so exp cannot overflow.
    return np.exp(logits - logits.max(-1, keepdims=True))


def replay_prior(offsets: np.ndarray, bins: int) -> np.ndarray:
    """Estimate the replay's law of the offset bin (catch-all last) from sampled offsets."""
    counts = np.bincount(np.minimum(offsets, bins) - 1, minlength=bins).astype(np.float64)
    return counts / counts.sum()


def _prediction_data(directory: Path, config, pairs: int = 4000):
    agent = load_agent(directory, config)
    replay = _policy_replay(agent, config.task, episodes=max(40, 2 * pairs // 50), seed=55_000)
    rng = np.random.default_rng(config.seed + 1)
    batch = replay.sample(pairs, config.gamma, rng)
    logits = critic_logits(agent, batch['state'], batch['future_state'], batch['action'])
    return agent, replay, batch, logits


def measure_predictions(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Figs. 5 and 13: per-bin predictions, confusion matrix, reliability and ECE (Eq. 6)."""
    agent, replay, batch, logits = _prediction_data(directory, config)
    dist = calibration.eq6_distribution(_ratios(logits), config.gamma)
    result = calibration.offset_ece(dist, batch['offset'])
    arrays = {'confusion': result['confusion'].tolist()}
    # The `offsets` variant beside the paper's form: Eq. 6 with the replay's offset law.
    law = replay_prior(batch['offset'], config.bins)
    # Pairs exactly 5 and 10 steps apart along the policy's own episodes.
    for gap in (5, 10):
        rows = []
        for start, steps in zip(replay.episode_start, replay.episode_steps):
            t = np.arange(0, steps - gap + 1)
            rows.append((start + t, start + t + gap))
        now = np.concatenate([r[0] for r in rows])[:1000]
        later = np.concatenate([r[1] for r in rows])[:1000]
        pair_logits = critic_logits(agent, replay.states[now], replay.states[later],
                                    replay.actions[now])
        pair = calibration.eq6_distribution(_ratios(pair_logits), config.gamma)
        arrays[f'gap{gap}_mean'] = pair.mean(0).tolist()
        weighted = _ratios(pair_logits) * law
        arrays[f'gap{gap}_mean_replay_law'] = (weighted / weighted.sum(-1, keepdims=True)
                                               ).mean(0).tolist()
        arrays[f'gap{gap}_argmax_share'] = float(np.mean(pair.argmax(1) == gap - 1))
    pairs = paths.pairs_file(out, directory)
    pairs.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(pairs, distributions=dist, offsets=batch['offset'])
    diagonal = np.trace(result['confusion']) / result['confusion'].sum()
    return {'ece': result['ece'], 'argmax_accuracy': float(diagonal),
            'gap5_argmax_is_5': arrays['gap5_argmax_share'],
            'gap10_argmax_is_10': arrays['gap10_argmax_share'],
            'pairs': int(len(dist)), 'arrays': arrays}


def measure_offsets(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Eq. 6 and Eq. 12 with the replay's offset law against the paper's Geom(gamma) prior."""
    from scipy import special, stats
    _, _, batch, logits = _prediction_data(directory, config)
    bins, gamma = config.bins, config.gamma
    geometric = calibration.geometric_prior(bins, gamma)
    empirical = replay_prior(batch['offset'], bins)
    ratios = _ratios(logits)
    dist_geo = calibration.eq6_distribution(ratios, gamma)
    weighted = ratios * empirical
    dist_rep = weighted / weighted.sum(-1, keepdims=True)
    ece_geo = calibration.offset_ece(dist_geo, batch['offset'])['ece']
    ece_rep = calibration.offset_ece(dist_rep, batch['offset'])['ece']
    # Eq. 12 under each law, in log space: log Q = logsumexp(logit + log prior).
    with np.errstate(divide='ignore'):
        log_q_geo = special.logsumexp(logits + np.log(geometric), axis=-1)
        log_q_rep = special.logsumexp(logits + np.log(empirical), axis=-1)
        catch_geo = np.exp(logits[:, -1] + np.log(geometric[-1]) - log_q_geo)
        catch_rep = np.exp(logits[:, -1] + np.log(max(empirical[-1], 1e-300)) - log_q_rep)
    return {'ece_geometric': ece_geo, 'ece_replay_law': ece_rep,
            'catch_all_label_share': float(empirical[-1]),
            'catch_all_prior_geometric': float(geometric[-1]),
            'catch_all_share_of_q_geometric': float(catch_geo.mean()),
            'catch_all_share_of_q_replay_law': float(catch_rep.mean()),
            'q_rank_correlation': float(stats.spearmanr(log_q_geo, log_q_rep)[0]),
            'arrays': {'replay_prior': empirical.tolist(), 'geometric_prior': geometric.tolist()}}


OPTIMISATION_KEYS = ('critic_loss', 'actor_loss', 'critic_grad_norm', 'actor_grad_norm')


def measure_optimisation(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Fig. 8: the last logged losses and gradient norms, and the final success."""
    progress = read_progress(directory)
    last = progress[-1]
    values = {f'final_{k}': float(last.get(k, math.nan)) for k in OPTIMISATION_KEYS}
    values['eval_success'] = float(last['eval_success'])
    return values


MEASURES = {'prop1': measure_prop1, 'prop2': measure_prop2, 'success': measure_success,
            'predictions': measure_predictions, 'offsets': measure_offsets,
            'optimisation': measure_optimisation}


def read_progress(directory: Path) -> list[dict]:
    """Return a run's progress.csv rows (the trainer's reader; torch is imported on first use)."""
    from training import learner_core
    return learner_core.read_progress(Path(directory) / 'progress.csv')
