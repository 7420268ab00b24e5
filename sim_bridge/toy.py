"""
The toy MDPs of paper Fig. 1, where MC distance regression goes wrong (Sec. 4.1).

States are one-hot vectors, so ``[state, goal]`` keeps the registry's layout and a relabelled
future state is exactly a commanded goal. Indices are 0-based: index k is state k+1 of the
figure. ``transition_matrix[s, a, s']`` is the exact table, for analysis; ``mc_distance`` and
``optimal_q`` compute the quantities the paper's propositions are about.

Fig. 1a, toy_trap (Proposition 1): from state 1, action a1 reaches the goal 4 with
probability p and falls into the absorbing trap 3 otherwise; a2 goes to 2, from where the goal
follows surely. MC regression gives d(1, a1, 4) = 1 < d(1, a2, 4) = 2 for every p, while
Q(1, a1, 4) = -(1 - gamma p)/(1 - gamma) < Q(1, a2, 4) = -(1 + gamma) whenever p < gamma.

Fig. 1b, toy_chain (Proposition 2): no control. 1 -> 2 with probability p (else 3), 2 -> 6
with probability p (else the trap 5), 3 -> 4 -> 6 surely. Then d(1,2) = d(2,6) = 1 but
d(1,6) = (2p^2 + 3(1-p)) / (p^2 + 1 - p) > 2: the triangle inequality fails.

The goal states (4, 6) and the traps are absorbing; episodes run the registry's fixed length
instead of terminating, as the goal-conditioned tasks do.
"""
from __future__ import annotations

import abc

import gymnasium as gym
import numpy as np

from sim_bridge.goal_task import GoalTask
from sim_bridge.tasks import TaskSpec


class ToyMDP(GoalTask):
    """A finite MDP with one-hot states, a known transition table and a fixed start state."""

    START = 0
    GOAL = 0

    def __init__(self, spec: TaskSpec, p: float = 0.1, gamma: float = 0.99,
                 goal_state: int | None = None, start_state: int | None = None,
                 random_goals: bool = False):
        super().__init__(spec)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f'{spec.name}: p must be in [0, 1], got {p}')
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f'{spec.name}: gamma must be in [0, 1), got {gamma}')
        self.p, self.gamma = float(p), float(gamma)
        self.transition_matrix = self.build_transitions(self.p)
        n_states, n_actions, _ = self.transition_matrix.shape
        assert (n_states, n_actions) == (spec.state_dim, spec.action_dim)
        # The figure's start and goal by default; random_goals draws a goal state per reset.
        self.goal_state = self.GOAL if goal_state is None else int(goal_state)
        self.start_state = self.START if start_state is None else int(start_state)
        self.random_goals = bool(random_goals)
        self.nodes = np.asarray(spec.goal_nodes, dtype=np.float64)
        self.action_space = gym.spaces.Discrete(n_actions)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (2 * n_states,), dtype=np.float64)
        self._cumulative = np.cumsum(self.transition_matrix, axis=-1)
        self._one_hot = np.eye(n_states)
        # Node-to-point distances per step would cost more than the MDP itself: the goal
        # distance is a lookup in node distances, from the goal's nearest node.
        self._node_distances = np.linalg.norm(self.nodes[:, None] - self.nodes[None], axis=-1)
        self._goal_node, self._off_node = self.goal_state, 0.0
        self.state = self.start_state

    @staticmethod
    @abc.abstractmethod
    def build_transitions(p: float) -> np.ndarray:
        """Return the (S, A, S) transition table of the MDP for trap/branch probability p."""

    # -- GoalTask hooks -------------------------------------------------------------------
    def _coerce_action(self, action) -> int:
        # An index, or a vector of per-action scores (the sim bridge sends vectors).
        action = np.asarray(action)
        index = int(action) if action.ndim == 0 else int(np.argmax(action))
        if not 0 <= index < self.action_space.n:
            raise ValueError(f'{self.spec_.name}: action {index} is not in '
                             f'0..{self.action_space.n - 1}')
        return index

    def _reset_sim(self, seed):
        self.state = self.start_state

    def _step_sim(self, action):
        row = self._cumulative[self.state, action]
        # Inverse-CDF sampling; min() guards the last bin against rounding of the cumsum.
        self.state = min(int(np.searchsorted(row, self.np_random.random(), side='right')),
                         len(row) - 1)

    def _state(self):
        return self._one_hot[self.state].copy()

    def _sample_goal_position(self):
        goal = self.goal_state
        if self.random_goals:
            goal = int(self.np_random.integers(len(self.nodes)))
        return self.nodes[goal].copy()

    def goal_point_position(self):
        return self.nodes[self.state].copy()

    def set_goal_position(self, position):
        super().set_goal_position(position)
        self._goal_node = self.spec_.nearest_node(self._goal_position)
        self._off_node = float(np.linalg.norm(self.nodes[self._goal_node] - self._goal_position))

    def goal_distance(self):
        if self._off_node:  # a goal between nodes: measure it exactly
            return super().goal_distance()
        return float(self._node_distances[self.state, self._goal_node])

    def ee_position(self):
        return self.goal_point_position()

    def joint_states(self):
        # A discrete MDP has no joints: one pseudo joint 'state' holds the 0-based state index.
        return ['state'], np.array([float(self.state)]), np.zeros(1)

    def place_goal_point(self, position):
        self.state = self.spec_.nearest_node(position)

    # -- analysis -------------------------------------------------------------------------
    def chain_under(self, policy=None) -> np.ndarray:
        """State-to-state matrix P_pi[s, s'] under ``policy`` (S, A) probabilities (uniform)."""
        n_states, n_actions, _ = self.transition_matrix.shape
        if policy is None:
            policy = np.full((n_states, n_actions), 1.0 / n_actions)
        return np.einsum('sa,sat->st', np.asarray(policy, dtype=np.float64),
                         self.transition_matrix)

    def hitting_probabilities(self, start: int, goal: int, first_action: int | None = None,
                              policy=None, horizon: int = 1000) -> np.ndarray:
        """f[k-1] = P(first visit of ``goal`` at step k), from ``start`` after ``first_action``."""
        chain = self.chain_under(policy)
        mass = (self.transition_matrix[start, first_action] if first_action is not None
                else chain[start]).copy()
        hits = np.zeros(horizon)
        for k in range(horizon):
            hits[k] = mass[goal]
            # Runs that have visited the goal leave the count: only first visits are summed.
            mass[goal] = 0.0
            mass = mass @ chain
        return hits

    def mc_distance(self, start: int, goal: int, first_action: int | None = None,
                    policy=None, horizon: int = 1000) -> float:
        """MC distance d(s, a, g) (Eq. 1): mean steps to the goal over the runs that reach it."""
        hits = self.hitting_probabilities(start, goal, first_action, policy, horizon)
        reached = hits.sum()
        if reached == 0.0:
            return float('inf')
        return float(np.arange(1, horizon + 1) @ hits / reached)

    def optimal_q(self, goal: int, tol: float = 1e-12) -> np.ndarray:
        """Optimal Q(s, a) for reward -1 per step off the goal, ending at the goal (Sec. 4.1)."""
        n_states, n_actions, _ = self.transition_matrix.shape
        value = np.zeros(n_states)
        while True:
            q = -1.0 + self.gamma * self.transition_matrix @ value
            new = q.max(axis=1)
            new[goal] = 0.0
            if np.max(np.abs(new - value)) < tol:
                return q
            value = new


class TrapTask(ToyMDP):
    """Fig. 1a: actions a1 (risky shortcut) and a2 (sure detour) from state 1."""

    START, GOAL = 0, 3

    @staticmethod
    def build_transitions(p):
        table = np.zeros((4, 2, 4))
        table[0, 0, 3], table[0, 0, 2] = p, 1.0 - p  # a1: goal 4 or trap 3
        table[0, 1, 1] = 1.0                          # a2: detour through 2
        table[1, :, 3] = 1.0                          # 2 -> 4 whatever the action
        table[2, :, 2] = 1.0                          # trap 3 is absorbing
        table[3, :, 3] = 1.0                          # so is the goal 4
        return table


class ChainTask(ToyMDP):
    """Fig. 1b: an uncontrolled chain; the single action does nothing."""

    START, GOAL = 0, 5

    @staticmethod
    def build_transitions(p):
        table = np.zeros((6, 1, 6))
        table[0, 0, 1], table[0, 0, 2] = p, 1.0 - p  # 1 -> 2 (unlikely) or 3
        table[1, 0, 5], table[1, 0, 4] = p, 1.0 - p  # 2 -> 6 or the trap 5
        table[2, 0, 3] = 1.0                          # 3 -> 4
        table[3, 0, 5] = 1.0                          # 4 -> 6
        table[4, 0, 4] = 1.0                          # trap 5 is absorbing
        table[5, 0, 5] = 1.0                          # so is the goal 6
        return table
