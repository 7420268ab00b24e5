"""
Batches with the later steps that TD and temporal-consistency algorithms need.

``sample_with_steps`` draws exactly what ``EpisodeReplay.sample`` draws (same episodes, same
t, same relabelled offset H, in the same order from ``rng``) and adds, from the same episode:

- ``next_state`` s_{t+1} (C-learning's positive goal and bootstrap state);
- ``mid_state``, ``mid_action`` = (s_{t+k}, a_{t+k}) with the action the replay recorded,
  ``mid_offset`` = k and ``mid_valid``, for the consistency loss (App. C.1).

k is uniform on {1, ..., min(H, max_step + 1) - 1}: k < H as the paper requires, and k <= h-1
(``max_step``) because the catch-all's consistency identity needs k <= h-1 (see
``quantities``). ``max_step=1`` gives the 1-step objective (Eq. 14). Rows with H = 1 have no
intermediate step: k = 0 and ``mid_valid`` False. a_{t+k} always exists, since t+k < t+H <= T.
``hindsight`` is the law of H, as in ``EpisodeReplay.sample`` ('uniform' for TD3 + HER).
"""
from __future__ import annotations

import numpy as np

from training.replay import EpisodeReplay, sample_offsets


def sample_with_steps(replay: EpisodeReplay, batch_size: int, gamma: float,
                      rng: np.random.Generator, max_step: int,
                      hindsight: str = 'geometric') -> dict[str, np.ndarray]:
    if replay.num_episodes == 0:
        raise ValueError('cannot sample from an empty replay buffer')
    if max_step < 1:
        raise ValueError(f'max_step must be >= 1, got {max_step}')
    n = replay.num_episodes
    episodes = rng.choice(n, size=batch_size, replace=n < batch_size)
    start, steps = replay.episode_start[episodes], replay.episode_steps[episodes]
    t = rng.integers(0, steps)
    offset = sample_offsets(steps - t, gamma, rng, hindsight)
    now = start + t
    choices = np.minimum(offset - 1, max_step)  # how many k are allowed: 1..choices
    mid = np.where(choices >= 1, 1 + np.floor(rng.random(batch_size) * choices), 0)
    mid = np.minimum(mid, choices).astype(np.int64)  # guards the (measure-zero) u -> 1 case
    return {
        'state': replay.states[now],
        'action': replay.actions[now],
        'future_state': replay.states[now + offset],
        'offset': offset,
        'next_state': replay.states[now + 1],
        'mid_state': replay.states[now + mid],
        'mid_action': replay.actions[now + mid],
        'mid_offset': mid,
        'mid_valid': choices >= 1,
    }
