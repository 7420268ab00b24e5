"""
``dnce train``: collect with parallel actors, relabel, update, evaluate, checkpoint.

Outputs in ``out_dir``: ``checkpoint.safetensors`` (latest), ``replay.npz`` (for --resume),
``progress.csv`` (one row per evaluation) and ``success.png``.
"""
from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sim_bridge import tasks
from training import checkpoint
from training.agent import Agent, pick_device
from training.config import TrainConfig
from training.evaluation import evaluate
from training.replay import EpisodeReplay

CSV_FIELDS = ('env_steps', 'updates', 'wall_s', 'eval_success', 'eval_steps_to_goal',
              'eval_final_distance', 'critic_loss', 'actor_loss', 'critic_accuracy', 'entropy',
              'consistency_loss', 'td_weight', 'alpha')


class NonFiniteLoss(RuntimeError):
    pass


def _save(out_dir: Path, agent: Agent, replay: EpisodeReplay, counters: dict,
          rng: np.random.Generator) -> None:
    checkpoint.save(out_dir / 'checkpoint.safetensors', _modules(agent), _optimizers(agent),
                    {'config': agent.config.to_dict(), 'task': agent.spec.name,
                     'counters': counters, 'rng': rng.bit_generator.state,
                     'torch_rng': torch.get_rng_state().tolist()})
    tmp = out_dir / 'replay.tmp.npz'
    np.savez(tmp, **replay.state_dict())
    tmp.replace(out_dir / 'replay.npz')


def _parse_cell(key: str, value: str | None):
    if value in (None, ''):
        return float('nan')  # a column this run's algorithm does not report
    return int(float(value)) if key in ('env_steps', 'updates') else float(value)


def _modules(agent: Agent) -> dict:
    return {'actor': agent.actor, 'critic': agent.critic, **agent.extra_modules()}


def _optimizers(agent: Agent) -> dict:
    return {'actor': agent.actor_optimizer, 'critic': agent.critic_optimizer,
            **agent.extra_optimizers()}


def _plot(out_dir: Path, rows: list[dict]) -> None:
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([r['env_steps'] for r in rows], [r['eval_success'] for r in rows], marker='o')
    ax.set_xlabel('environment steps')
    ax.set_ylabel('evaluation success')
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / 'success.png', dpi=120)
    plt.close(fig)


def train(config: TrainConfig, out_dir: str | Path, resume: bool = False,
          device: str | None = None, progress: bool = True) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    spec = tasks.get_spec(config.task)
    agent = Agent(spec, config, pick_device(device))
    replay = EpisodeReplay(spec.state_dim, spec.action_dim, config.replay_capacity,
                           np.uint8 if spec.is_image else np.float32)
    counters = {'env_steps': 0, 'updates': 0, 'wall_s': 0.0, 'episodes': 0}
    rows: list[dict] = []
    if resume:
        tensors, meta = checkpoint.read(out_dir / 'checkpoint.safetensors')
        checkpoint.load_into(tensors, _modules(agent), _optimizers(agent))
        counters = meta['counters']
        rng.bit_generator.state = meta['rng']
        torch.set_rng_state(torch.tensor(meta['torch_rng'], dtype=torch.uint8))
        with np.load(out_dir / 'replay.npz', allow_pickle=False) as saved:
            replay.load_state_dict(saved)
        if (out_dir / 'progress.csv').exists():
            with open(out_dir / 'progress.csv') as f:
                rows = [{k: _parse_cell(k, v) for k, v in r.items()} for r in csv.DictReader(f)]
    agent.updates = counters['updates']

    envs = [tasks.make(config.task) for _ in range(config.num_envs)]
    eval_env = tasks.make(config.task)
    # Fresh episodes after a resume: partial episodes are not part of the checkpoint.
    episode_seed = config.seed * 100_003 + counters['episodes']
    obs = np.stack([env.reset(seed=episode_seed + i)[0] for i, env in enumerate(envs)])
    counters['episodes'] += len(envs)
    traj_states = [[spec.state_from_obs(o)] for o in obs]
    traj_actions: list[list] = [[] for _ in envs]

    start = time.perf_counter() - counters['wall_s']
    metrics: dict[str, float] = {}
    update_credit = 0.0
    next_eval = (counters['env_steps'] // config.eval_every + 1) * config.eval_every
    bar = tqdm(total=config.total_env_steps, initial=counters['env_steps'], disable=not progress,
               unit='step', desc=f'{config.algo} {config.task}', mininterval=2.0)
    while counters['env_steps'] < config.total_env_steps:
        actions = agent.act(obs, deterministic=False)
        for i, env in enumerate(envs):
            next_obs, _, terminated, truncated, _ = env.step(actions[i])
            traj_actions[i].append(actions[i])
            traj_states[i].append(spec.state_from_obs(next_obs))
            if terminated or truncated:
                replay.add_episode(np.array(traj_states[i]), np.array(traj_actions[i]))
                next_obs, _ = env.reset(seed=config.seed * 100_003 + counters['episodes'])
                counters['episodes'] += 1
                traj_states[i], traj_actions[i] = [spec.state_from_obs(next_obs)], []
            obs[i] = next_obs
        counters['env_steps'] += len(envs)
        bar.update(len(envs))

        if replay.num_transitions >= config.min_replay:
            update_credit += len(envs) * config.updates_per_env_step
            while update_credit >= 1.0:
                metrics = agent.update(agent.sample_batch(replay, rng))
                update_credit -= 1.0
                if not all(math.isfinite(v) for v in metrics.values()):
                    raise NonFiniteLoss(
                        f'non-finite loss at update {agent.updates}: {metrics}; the last finite '
                        f'checkpoint is kept in {out_dir / "checkpoint.safetensors"}')

        if counters['env_steps'] >= next_eval or counters['env_steps'] >= config.total_env_steps:
            next_eval += config.eval_every
            result = evaluate(eval_env, lambda o: agent.act(o, deterministic=True),
                              config.eval_episodes, seed=10_000_019 + config.seed)
            counters['updates'] = agent.updates
            counters['wall_s'] = time.perf_counter() - start
            row = {'env_steps': counters['env_steps'], 'updates': agent.updates,
                   'wall_s': round(counters['wall_s'], 1), 'eval_success': result['success'],
                   'eval_steps_to_goal': result['steps_to_goal'],
                   'eval_final_distance': result['final_distance'],
                   **{k: metrics.get(k, float('nan')) for k in CSV_FIELDS[6:]}}
            rows.append(row)
            with open(out_dir / 'progress.csv', 'w', newline='') as f:
                writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
                writer.writeheader()
                writer.writerows(rows)
            _save(out_dir, agent, replay, counters, rng)
            bar.set_postfix(success=f'{result["success"]:.2f}',
                            loss=f'{metrics.get("critic_loss", float("nan")):.3f}')
    bar.close()
    _plot(out_dir, rows)
    summary = {'task': config.task, 'algo': config.algo, 'seed': config.seed,
               'env_steps': counters['env_steps'], 'updates': agent.updates,
               'wall_s': round(counters['wall_s'], 1), 'final_success': rows[-1]['eval_success'],
               'best_success': max(r['eval_success'] for r in rows), 'device': str(agent.device)}
    (out_dir / 'summary.json').write_text(json.dumps(summary, indent=2))
    return summary
