"""
The whole of policy_node's decision making, without ROS: goal -> state -> command.

``PolicyController`` holds the actor (``GoalReachingPolicy``), the goal's outcome tracker, the
stop latch and the workspace, and turns each state into a ``Command`` (the action, its twist,
the gripper channel and, when this state decided it, the goal's outcome). The node only
converts messages and publishes what it is handed.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from sim_bridge import health
from sim_bridge.tasks import TaskSpec
from dnce_ros.control.commands import (GoalOutcome, GoalTracker, Workspace,
                                       approaches_directly, ee_position_of, final_approach,
                                       twist_command)
from dnce_ros.control.policy import GoalReachingPolicy


@dataclasses.dataclass
class GoalStart:
    """A goal that has just become the one acted on, and the goal it replaced."""

    position: np.ndarray
    key: int | None               # its stamp (ns), None when unstamped
    replaced: GoalOutcome | None  # the previous goal's outcome, if it was still open


@dataclasses.dataclass
class Command:
    action: np.ndarray
    twist: np.ndarray | None  # linear velocity, m/s in world; None for discrete tasks
    gripper: float | None     # the action's gripper channel, for tasks that have one
    outcome: GoalOutcome | None = None
    started: GoalStart | None = None  # a goal that waited for this state's stamp


# A goal stamped at most this many control periods after the newest state waits for the first
# state of its time. sim_bridge stamps an episode's goal with the stamp of the episode's first
# observation and sends both at once; one executor takes the goal first, so without the wait
# the previous episode's last state would be judged against the next goal. A robot's user
# stamping a goal "now" gets it from the next state on, at most a period later.
GOAL_DEFER_PERIODS = 2


class PolicyController:
    """Answer states with commands for the current goal; stop and cancel are honoured."""

    def __init__(self, spec: TaskSpec, actor, deterministic: bool, seed: int,
                 workspace: Workspace, timeout_steps: int = 0,
                 final_approach_radius: float = 0.0):
        self.spec = spec
        self.final_approach_radius = final_approach_radius
        self.approaches_directly = approaches_directly(spec)  # a task fact: once, not per step
        self.policy = GoalReachingPolicy(spec, actor, deterministic, seed)
        self.tracker = GoalTracker(spec, timeout_steps)
        self.workspace = workspace
        self.stopped = False
        self.gripper_index = (spec.action_labels.index('gripper')
                              if 'gripper' in spec.action_labels else None)
        self.observations = health.Meter()
        self.actions = health.Meter()
        self.rejected: dict[str, int] = {}
        self.newest_key: int | None = None
        self.pending: tuple[np.ndarray, int] | None = None
        self.defer_ns = int(round(GOAL_DEFER_PERIODS * spec.control_dt * 1e9))

    def reject(self, kind: str) -> None:
        self.rejected[kind] = self.rejected.get(kind, 0) + 1

    @property
    def has_goal(self) -> bool:
        return self.policy.goal is not None

    def set_goal(self, position, key: int | None = None) -> GoalStart | None:
        """
        Accept a goal stamped ``key`` (ns); ValueError says why it is refused.

        Return its GoalStart when it applies at once; None when its stamp lies just ahead
        of the newest state (``GOAL_DEFER_PERIODS``): then the first state of its time starts
        it (``Command.started``). A goal waiting for its time that a newer one supersedes
        never starts and has no outcome.
        """
        problem = self.spec.goal_position_problem(position)
        if problem:
            raise ValueError(problem)
        position = np.asarray(position, dtype=np.float64).copy()
        newest = self.newest_key
        if key and newest is not None and 0 < key - newest <= self.defer_ns:
            self.pending = (position, key)
            return None
        self.pending = None
        return self._start(position, key)

    def _start(self, position: np.ndarray, key: int | None) -> GoalStart:
        self.policy.set_goal_position(position)
        return GoalStart(position, key, self.tracker.new_goal(position))

    def cancel(self) -> GoalOutcome | None:
        """Drop the goal (and one waiting for its time): no command until the next one."""
        self.pending = None
        self.policy.goal = None
        self.policy.goal_position = None
        return self.tracker.cancel()

    def zero(self) -> Command:
        """Return the all-zero command (stop, cancel)."""
        action = np.zeros(self.spec.action_dim)
        twist = None if twist_command(self.spec, action, np.zeros(3), self.workspace) is None \
            else np.zeros(3)
        return Command(action, twist, 0.0 if self.gripper_index is not None else None)

    def command(self, state: np.ndarray, key: int, actor_input=None,
                twist: bool = True) -> Command | None:
        """
        Return the command for a state vector (stamp ``key``), or None without a goal.

        ``actor_input`` is what the actor sees when it is not the state vector (the camera
        frame of an image task); the state vector still decides the goal's outcome.
        ``twist=False`` skips the Cartesian command (nobody listens to it).
        """
        started = None
        if self.pending is not None and key >= self.pending[1]:
            started = self._start(*self.pending)
            self.pending = None
        self.newest_key = key if self.newest_key is None else max(self.newest_key, key)
        if not self.has_goal:
            return None
        outcome = None if self.spec.is_image and state is None \
            else self.tracker.observe(state, key)
        action = self.policy.act(state if actor_input is None else actor_input)
        if state is not None and self.approaches_directly:
            action = final_approach(self.spec, action, state, self.policy.goal_position,
                                    self.final_approach_radius)
        if self.stopped:
            action = np.zeros_like(action)
        # Without a state vector (an image task's frame came alone) there is no position to
        # keep inside the workspace: no twist rather than one clamped against a guess.
        velocity = None if state is None or not twist else twist_command(
            self.spec, action, ee_position_of(self.spec, state), self.workspace)
        gripper = None if self.gripper_index is None else float(action[self.gripper_index])
        return Command(action, velocity, gripper, outcome, started)
