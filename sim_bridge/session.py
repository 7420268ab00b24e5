"""
The simulation side of the bridge, without ROS: episodes, goals, resets and sim time.

An episode runs while a goal is set. It ends on success (when ``end_on_success``) or after
``max_episode_steps``; then the session either resets itself (``auto_reset``, for training)
or holds the robot where it is until the next goal or reset (for users sending goals).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from sim_bridge import tasks


@dataclasses.dataclass
class EpisodeEnd:
    episode: int
    steps: int
    success: bool
    reason: str  # 'success', 'time_limit' or 'reset'
    final_distance: float


class SimSession:
    def __init__(self, task: str, seed: int = 0, max_episode_steps: int = 0,
                 end_on_success: bool = True, auto_reset: bool = False,
                 sample_goals: bool = False, **task_kwargs):
        self.spec = tasks.get_spec(task)
        self.env = tasks.make(task, **task_kwargs)
        self.max_episode_steps = max_episode_steps or self.spec.episode_steps
        self.end_on_success = end_on_success
        self.auto_reset = auto_reset
        self.sample_goals = sample_goals
        self.seed = seed
        self.sim_time = 0.0
        self.episode = 0
        self.steps = 0
        self.running = False
        self.has_goal = False
        self._resets = 0
        self._reset_env()

    def _reset_env(self) -> None:
        self.env.reset(seed=self.seed + self._resets)
        self._resets += 1
        self.steps = 0
        self.has_goal = self.sample_goals  # the env sampled one; otherwise wait for a user's
        self.running = self.has_goal

    def reset(self) -> EpisodeEnd | None:
        """
        Put the robot back to its start state; a running episode ends (reason 'reset').

        Without ``sample_goals`` the next episode starts when the next goal arrives.
        """
        end = None
        if self.running:
            end = EpisodeEnd(self.episode, self.steps, False, 'reset', self.env.goal_distance())
            self.episode += 1
        self._reset_env()
        return end

    def set_goal(self, position) -> None:
        """Command a goal; ValueError names the problem. Starts an episode if none runs."""
        problem = self.spec.goal_position_problem(position)
        if problem:
            raise ValueError(problem)
        self.env.set_goal_position(position)
        self.has_goal = True
        if not self.running:
            self.running = True
            self.steps = 0

    @property
    def goal_position(self) -> np.ndarray:
        return self.env.goal_position

    def state(self) -> np.ndarray:
        return self.env.observation()[:self.spec.state_dim]

    def step(self, action: np.ndarray) -> EpisodeEnd | None:
        """Advance one control step; return the EpisodeEnd if this step ended the episode."""
        if not self.running:
            raise RuntimeError('no episode is running (set a goal or reset first)')
        _, _, terminated, _, info = self.env.step(action)
        self.steps += 1
        self.sim_time += self.spec.control_dt
        success = bool(info['is_success'])
        if not ((success and self.end_on_success) or terminated
                or self.steps >= self.max_episode_steps):
            return None
        end = EpisodeEnd(self.episode, self.steps, success,
                         'success' if success else 'time_limit', self.env.goal_distance())
        self.episode += 1
        self.running = False
        if self.auto_reset:
            self._reset_env()
        return end
