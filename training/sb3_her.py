"""
What a user would pick instead: Stable-Baselines3 SAC + HER on the same tasks and success rule.

``HerGoalEnv`` presents a registry task as the goal-env dict that SB3's ``HerReplayBuffer``
needs, as gymnasium-robotics' own Fetch envs do: ``observation`` = the state,
``achieved_goal`` = the goal point's position in it (the gripper, the block, the puck),
``desired_goal`` = the commanded position (``spec.goal_point_of`` the goal half). The sparse
reward is 0 where ``spec.points_reached`` holds, else -1 (the Fetch convention), so SB3
learns from the same success rule that ``dnce eval`` measures.

Evaluation is ``training.evaluation.evaluate`` on the registry env with the policy mode and
the seeds of ``dnce train`` (10 000 019 + seed), so the two progress.csv files compare row
for row. SB3's own ``save``/``load`` pickle, so nothing here writes or reads a model file:
the run directory holds progress.csv and summary.json only.

Hyper-parameters: the rl-baselines3-zoo settings for SAC + HER on FetchReach (gamma 0.95,
learning rate 1e-3, batch 256, 4 future goals per transition, learned entropy coefficient,
1000 random steps first), with (256, 256) networks; FetchPush uses (256, 256, 256), batch
512 and tau 0.05 (the zoo tunes push for TQC with larger networks; that is not in SB3).
"""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from sim_bridge import tasks

SETTINGS = {
    'default': dict(gamma=0.95, learning_rate=1e-3, batch_size=256, tau=0.005,
                    learning_starts=1000, net_arch=[256, 256]),
    'fetch_push': dict(gamma=0.95, learning_rate=1e-3, batch_size=512, tau=0.05,
                       learning_starts=1000, net_arch=[256, 256, 256]),
}
CSV_FIELDS = ('env_steps', 'updates', 'wall_s', 'eval_success', 'eval_steps_to_goal',
              'eval_final_distance')


class HerGoalEnv(gym.Env):
    """A registry task as a goal env: dict observations and a vectorised ``compute_reward``."""

    metadata = {'render_modes': []}

    def __init__(self, task: str):
        self.spec_ = spec = tasks.get_spec(task)
        if spec.is_image or spec.discrete_actions:
            raise ValueError(f'{task}: SAC + HER needs a state task with continuous actions')
        self.task = tasks.make(task)
        if not spec.goal_position_slots:
            raise ValueError(f'{task}: SAC + HER needs a task whose goal is a position')
        low = np.full(spec.state_dim, -np.inf)
        goal_box = gym.spaces.Box(-np.inf, np.inf, (spec.position_dims,), np.float64)
        self.observation_space = gym.spaces.Dict({
            'observation': gym.spaces.Box(low, -low, dtype=np.float64),
            'achieved_goal': goal_box, 'desired_goal': goal_box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (spec.action_dim,), np.float32)

    def as_dict(self, flat: np.ndarray) -> dict:
        """Split flat ``[state, goal]`` observations (any batch shape) into the goal-env dict."""
        flat = np.asarray(flat, dtype=np.float64)
        state, goal = flat[..., :self.spec_.state_dim], flat[..., self.spec_.state_dim:]
        return {'observation': state,
                'achieved_goal': self.spec_.goal_point_of(self.spec_.goal_from_state(state)),
                'desired_goal': self.spec_.goal_point_of(goal)}

    def compute_reward(self, achieved_goal, desired_goal, info):
        # The registry's rule itself, so SB3 and `dnce eval` cannot disagree on success.
        reached = self.spec_.points_reached(np.asarray(achieved_goal), np.asarray(desired_goal))
        return reached.astype(np.float32) - 1.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        obs, info = self.task.reset(seed=seed, options=options)
        return self.as_dict(obs), info

    def step(self, action):
        obs, _, terminated, truncated, info = self.task.step(action)
        d = self.as_dict(obs)
        reward = float(self.compute_reward(d['achieved_goal'], d['desired_goal'], info))
        return d, reward, terminated, truncated, info


def train_sac_her(task: str, steps: int, seed: int, out_dir: str | Path,
                  eval_every: int = 1000, eval_episodes: int = 50, threads: int | None = None,
                  **overrides) -> dict:
    """
    Train SB3 SAC + HER for ``steps`` env steps; write progress.csv and summary.json.

    ``overrides`` replace entries of ``SETTINGS`` (e.g. ``net_arch=[32, 32]`` in tests).
    """
    import torch
    from stable_baselines3 import SAC, HerReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback

    from training.evaluation import evaluate
    if threads:
        torch.set_num_threads(threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = dict(SETTINGS['default'], **SETTINGS.get(task, {}), **overrides)
    env = HerGoalEnv(task)
    model = SAC('MultiInputPolicy', env, replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy='future'),
                gamma=s['gamma'], learning_rate=s['learning_rate'], batch_size=s['batch_size'],
                tau=s['tau'], learning_starts=s['learning_starts'], buffer_size=1_000_000,
                ent_coef='auto', policy_kwargs=dict(net_arch=s['net_arch']), seed=seed,
                device='cpu', verbose=0)
    eval_env = HerGoalEnv(task)
    rows: list[dict] = []
    start = time.perf_counter()

    def act(flat_batch):
        return model.predict(eval_env.as_dict(flat_batch), deterministic=True)[0]

    def evaluate_now(env_steps):
        r = evaluate(eval_env.task, act, eval_episodes, seed=10_000_019 + seed)
        rows.append({'env_steps': env_steps, 'updates': int(model._n_updates),
                     'wall_s': round(time.perf_counter() - start, 1),
                     'eval_success': r['success'], 'eval_steps_to_goal': r['steps_to_goal'],
                     'eval_final_distance': r['final_distance']})
        with open(out / 'progress.csv', 'w', newline='') as f:
            writer = csv.DictWriter(f, CSV_FIELDS)
            writer.writeheader()
            writer.writerows(rows)

    class Every(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                evaluate_now(self.num_timesteps)
            return True

    # SB3's own bar needs rich, which is not a dependency; dnce's CSV carries the progress.
    model.learn(total_timesteps=steps, callback=Every(), progress_bar=False)
    if not rows or rows[-1]['env_steps'] != steps:
        evaluate_now(steps)
    summary = {'task': task, 'algo': 'sb3_sac_her', 'seed': seed, 'env_steps': steps,
               'updates': int(model._n_updates), 'wall_s': round(time.perf_counter() - start, 1),
               'final_success': rows[-1]['eval_success'],
               'best_success': max(r['eval_success'] for r in rows), 'settings': s}
    (out / 'summary.json').write_text(json.dumps(summary, indent=2))
    return summary
