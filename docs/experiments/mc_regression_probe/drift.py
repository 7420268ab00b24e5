"""
What an MC regressor's data says about the step toward a goal, and what the regressor learned.

Usage: python drift.py RUN_DIR   (a fetch_reach mc_regression run with its replay.npz, e.g.
       ``python variants.py frozen 10000 RUN_DIR``)

1. From the replay alone: over every pair (s_t, a_t, g = gripper position at t+H) of an
   episode, the mean H when a_t points toward g (cosine > 0.5) and away (< -0.5), by distance
   |g - s_t|. This is the Bayes-optimal regressor's preference, whatever the network.
2. From the trained regressor: d(s, toward) against d(s, away) on 4000 replay pairs, and its
   mean over the same pairs for the eight corners of the position box (a goal-independent
   effect of the action when it varies across corners).
"""
import sys
from pathlib import Path

import numpy as np
import torch

from training import steps
from training.config import TrainConfig
from training.experiments.measures import load_agent


def replay_law(states, actions, starts, lengths) -> None:
    rows = [(e, t, h) for e in range(len(starts)) for t in range(lengths[e])
            for h in range(1, lengths[e] + 1 - t)]
    e, t, h = np.array(rows).T
    base = starts[e]
    s, g, a = states[base + t, :3], states[base + t + h, :3], actions[base + t, :3]
    r = np.linalg.norm(g - s, axis=1)
    cos = ((g - s) * a).sum(1) / (np.linalg.norm(a, axis=1) * r + 1e-9)
    for low, high in ((0, 0.03), (0.03, 0.06), (0.06, 0.1), (0.1, 0.2)):
        band = (r >= low) & (r < high)
        toward, away = band & (cos > 0.5), band & (cos < -0.5)
        print(f'|g - s| in [{low}, {high}) m: E[H | toward] {h[toward].mean():.1f} '
              f'({toward.sum()} pairs), E[H | away] {h[away].mean():.1f} ({away.sum()})')
    drift = np.array([states[starts[i] + lengths[i], :3] - states[starts[i], :3]
                      for i in range(len(starts))])
    print('mean displacement over an episode (m):', np.round(drift.mean(0), 3))


def regressor(run: Path, states, starts) -> None:
    config = TrainConfig(task='fetch_reach', algo='mc_regression', seed=0,
                         total_env_steps=10_000, min_replay=2000)
    agent = load_agent(run, config)
    rng = np.random.default_rng(0)
    e, t, h = (rng.integers(0, len(starts), 4000), rng.integers(0, 40, 4000),
               rng.integers(1, 10, 4000))
    s = states[starts[e] + t]
    g = np.zeros_like(s)
    g[:, :3] = states[starts[e] + t + h, :3]
    unit = (g[:, :3] - s[:, :3]) / np.linalg.norm(g[:, :3] - s[:, :3], axis=1, keepdims=True)

    def d(action):
        with torch.no_grad():
            a = torch.tensor(action, dtype=torch.float32)
            return steps._diagonal(agent, torch.tensor(s), a, torch.tensor(g))[..., 0].numpy()

    toward = np.c_[unit, np.zeros(len(unit))]
    d_toward, d_away = d(toward), d(-toward)
    print(f'regressed d: toward {d_toward.mean():.1f}, away {d_away.mean():.1f}; toward '
          f'lower in {np.mean(d_toward < d_away):.2f} of the pairs')
    for corner in ([x, y, z, 0.0] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)):
        print('corner', corner[:3], f'mean d {d(np.repeat([corner], len(s), 0)).mean():.2f}')


def main():
    run = Path(sys.argv[1])
    replay = np.load(run / 'replay.npz')
    states, actions = replay['states'], replay['actions']
    starts, lengths = replay['episode_start'], replay['episode_steps']
    replay_law(states, actions, starts, lengths)
    regressor(run, states, starts)


if __name__ == '__main__':
    main()
