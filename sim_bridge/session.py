"""
The simulation side of the bridge, without ROS: episodes, goals, resets and sim time.

An episode runs while a goal is set. It ends on success (when ``end_on_success``) or after
``max_episode_steps``; then the session either resets itself (``auto_reset``, for training)
or holds the robot where it is until the next goal or reset (for users sending goals).
Sim time never repeats across episodes: a new episode starts one control step after the
previous one ended, so every observation has a stamp of its own and the terminal state of one
episode cannot be confused with the first state of the next.

``state()`` is the task's state vector for every task, image tasks included; an image task's
camera frame (``image()``) is the one its last observation was built from, and its goal render
is ``goal_image()``, so the bridge renders nothing beyond what the env already did.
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
    # Sim time of the end (the stamp of the terminal observation) and the terminal state
    # s_T, which a learner needs to pair the last (s, a, s').
    time: float = 0.0
    final_state: np.ndarray | None = None
    # Image tasks: the camera frame of s_T (the same stamp), before a reset replaces it.
    final_image: np.ndarray | None = None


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
        self._last_end: float | None = None
        self._obs: np.ndarray | None = None
        self._reset_env()

    @property
    def is_image(self) -> bool:
        return self.spec.is_image

    def _reset_env(self) -> None:
        self._obs, _ = self.env.reset(seed=self.seed + self._resets)
        self._resets += 1
        self.steps = 0
        self.has_goal = self.sample_goals  # the env sampled one; otherwise wait for a user's
        self.running = self.has_goal
        if self.running:
            self._begin_episode()

    def _begin_episode(self) -> None:
        if self._last_end is not None and self.sim_time < self._last_end + self.spec.control_dt:
            self.sim_time = self._last_end + self.spec.control_dt

    def _end(self, success: bool, reason: str) -> EpisodeEnd:
        end = EpisodeEnd(self.episode, self.steps, success, reason, self.env.goal_distance(),
                         self.sim_time, np.array(self.state(), dtype=np.float64),
                         self.image().copy() if self.is_image else None)
        self._last_end = self.sim_time
        self.episode += 1
        return end

    def reset(self) -> EpisodeEnd | None:
        """
        Put the robot back to its start state; a running episode ends (reason 'reset').

        Without ``sample_goals`` the next episode starts when the next goal arrives.
        """
        end = None
        if self.running:
            end = self._end(False, 'reset')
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
            self._begin_episode()

    @property
    def goal_position(self) -> np.ndarray:
        return self.env.goal_position

    def state(self) -> np.ndarray:
        """Return the state vector (labels ``spec.state_labels``), also for image tasks."""
        return self.env.state_vector()

    def image(self) -> np.ndarray:
        """Return the camera frame (H, W, 3) uint8 of the current state; image tasks only."""
        if not self.is_image:
            raise ValueError(f'{self.spec.name} is not an image task')
        return self._obs[..., :self.spec.image_shape[-1]]

    def goal_image(self) -> np.ndarray:
        """Return the render of the current goal (H, W, 3) uint8; image tasks only."""
        if not self.is_image:
            raise ValueError(f'{self.spec.name} is not an image task')
        return self.env.goal_image

    def step(self, action: np.ndarray) -> EpisodeEnd | None:
        """Advance one control step; return the EpisodeEnd if this step ended the episode."""
        if not self.running:
            raise RuntimeError('no episode is running (set a goal or reset first)')
        self._obs, _, terminated, _, info = self.env.step(action)
        self.steps += 1
        self.sim_time += self.spec.control_dt
        success = bool(info['is_success'])
        if not ((success and self.end_on_success) or terminated
                or self.steps >= self.max_episode_steps):
            return None
        end = self._end(success, 'success' if success else 'time_limit')
        self.running = False
        if self.auto_reset:
            self._reset_env()
        return end


class HeldAction:
    """
    Real-time mode's command: the latest action, replaced by zero motion once it is stale.

    A policy that dies or stalls must not leave the robot driving on its last command: an
    action older than ``timeout`` seconds (0 = never stale) gives zeros until the next fresh
    one. ``current`` reports the moment it went stale once, so the node warns once per loss.
    """

    def __init__(self, dim: int, timeout: float = 0.5):
        self.zero = np.zeros(dim)
        self.timeout = timeout
        self.action = self.zero
        self.received_at: float | None = None
        self.stale = False
        self.expiries = 0

    def set(self, action: np.ndarray, now: float) -> None:
        self.action, self.received_at, self.stale = np.asarray(action), now, False

    def clear(self) -> None:
        self.action, self.received_at, self.stale = self.zero, None, False

    def current(self, now: float) -> tuple[np.ndarray, bool]:
        """Return (the action to apply, True exactly when it has just gone stale)."""
        if self.received_at is None:
            return self.zero, False
        if self.timeout > 0 and now - self.received_at > self.timeout:
            went_stale = not self.stale
            if went_stale:
                self.stale = True
                self.expiries += 1
            return self.zero, went_stale
        return self.action, False
