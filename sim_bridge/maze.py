"""
maze2d_stochastic: a point mass in a 2-D maze whose every action is corrupted by noise.

Paper Fig. 10 and App. D.4: start and goal are drawn uniformly from the free cells, an action
in [-1, 1]^2 is the displacement to the next state, walls block, and noise is added to every
action. paper.txt keeps only the caption of Fig. 10, not its picture, so the layout is the
11x11 four-rooms maze of the official contrastive RL point environments (the family the
paper's code base provides), drawn below with x along columns and y along rows, each cell
1 x 1 (``#`` wall, ``.`` free)::

    y=0   . . . . . # . . . . .
          . . . . . # . . . . .
          . . . . . . . . . . .      doorway between the top rooms
          . . . . . # . . . . .
          . . . . . # . . . . .
    y=5   # . # # # # . . . . .      doorway between the left rooms
          . . . . . # # # . # #      doorway between the right rooms
          . . . . . # . . . . .
          . . . . . # . . . . .
          . . . . . . . . . . .      doorway between the bottom rooms
    y=10  . . . . . # . . . . .

Other choices, each a constructor argument:

- Noise: the caption says "uniform random noise N(0, 0.5)"; we read it as Gaussian with
  standard deviation 0.5 per axis. As in the official point env, the noisy action is clipped
  back to [-1, 1], so a step never moves more than one cell per axis.
- Movement: the displacement is applied in 10 sub-steps, one axis at a time, and a sub-step
  that would enter a wall or leave the map is dropped (the point slides along walls).
- Success: within 1.0 (one cell) of the goal. The official point env rewards < 2.0, which in
  this maze counts 8.9% of random start/goal pairs as solved at reset, often through a wall
  (2.4% with 1.0).
- Episodes: 50 steps, as the official point env for maps of this size.

The dynamics are plain numpy (``PointMaze``); nothing here needs MuJoCo.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from sim_bridge.goal_task import GoalTask
from sim_bridge.tasks import TaskSpec

LAYOUTS = {
    'four_rooms': (
        '.....#.....',
        '.....#.....',
        '...........',
        '.....#.....',
        '.....#.....',
        '#.####.....',
        '.....###.##',
        '.....#.....',
        '.....#.....',
        '...........',
        '.....#.....',
    ),
    # The same footprint without inner walls: isolates the effect of the noise.
    'open': ('.' * 11,) * 11,
}


class PointMaze:
    """Point-mass dynamics on a wall grid: the maze's 'raw' simulator."""

    SUBSTEPS = 10

    def __init__(self, layout: str | tuple[str, ...] = 'four_rooms', noise_std: float = 0.5):
        rows = LAYOUTS[layout] if isinstance(layout, str) else tuple(layout)
        self.walls = np.array([[c == '#' for c in row] for row in rows], dtype=bool)
        self.height, self.width = self.walls.shape
        self.noise_std = float(noise_std)
        self._wall_rows = [list(map(bool, row)) for row in self.walls]
        self._free_cells = np.argwhere(~self.walls)  # (row, col) pairs
        self.position = np.zeros(2)

    def blocked(self, x: float, y: float) -> bool:
        if not (0.0 <= x <= self.width and 0.0 <= y <= self.height):
            return True
        col, row = min(int(x), self.width - 1), min(int(y), self.height - 1)
        return self._wall_rows[row][col]

    def sample_free(self, rng: np.random.Generator) -> np.ndarray:
        row, col = self._free_cells[rng.integers(len(self._free_cells))]
        return np.array([col, row], dtype=np.float64) + rng.uniform(0.0, 1.0, 2)

    def step(self, action, rng: np.random.Generator) -> np.ndarray:
        """Move by the noisy, clipped action; returns the displacement actually made."""
        noise = rng.normal(0.0, self.noise_std, 2)
        # Python floats throughout: a step is ~20 scalar wall checks, and numpy's per-call
        # overhead on 2-vectors would cost more than the arithmetic.
        a = [min(1.0, max(-1.0, min(1.0, max(-1.0, float(u))) + float(e)))
             for u, e in zip(action, noise)]
        x, y = float(self.position[0]), float(self.position[1])
        start = (x, y)
        dx, dy = a[0] / self.SUBSTEPS, a[1] / self.SUBSTEPS
        for _ in range(self.SUBSTEPS):
            if not self.blocked(x + dx, y):
                x += dx
            if not self.blocked(x, y + dy):
                y += dy
        self.position = np.array([x, y])
        return np.array([x - start[0], y - start[1]])


class MazeTask(GoalTask):
    """The registry's maze2d_stochastic: state (x, y), goal (x_goal, y_goal)."""

    def __init__(self, spec: TaskSpec, layout: str | tuple[str, ...] = 'four_rooms',
                 noise_std: float = 0.5):
        super().__init__(spec)
        self.maze = PointMaze(layout, noise_std)
        if (self.maze.width, self.maze.height) != tuple(spec.goal_high[:2]):
            raise ValueError(f'{spec.name}: the layout must be {spec.goal_high[0]:g} x '
                             f'{spec.goal_high[1]:g} cells to match the goal space')
        size = np.array([self.maze.width, self.maze.height] * 2, dtype=np.float64)
        self.observation_space = gym.spaces.Box(np.zeros(4), size, dtype=np.float64)
        self._velocity = np.zeros(2)

    def _coerce_action(self, action):
        # PointMaze.step clips (before and after the noise); no second clip here.
        return np.asarray(action, dtype=np.float64)

    def _reset_sim(self, seed):
        self.maze.position = self.maze.sample_free(self.np_random)
        self._velocity = np.zeros(2)

    def _step_sim(self, action):
        self._velocity = self.maze.step(action, self.np_random) / self.spec_.control_dt

    def _state(self):
        return self.maze.position.copy()

    def _sample_goal_position(self):
        return np.append(self.maze.sample_free(self.np_random), 0.0)

    def goal_point_position(self):
        return np.append(self.maze.position, 0.0)

    def goal_distance(self):
        # The same distance as GoalTask's (both z are 0) at a fraction of the cost per step.
        (x, y), (gx, gy) = self.maze.position, self._goal_position[:2]
        return math.hypot(x - gx, y - gy)

    def ee_position(self):
        return self.goal_point_position()

    def joint_states(self):
        # The point mass moves on two planar slide joints.
        return ['agent_x', 'agent_y'], self.maze.position.copy(), self._velocity.copy()

    def place_goal_point(self, position):
        self.maze.position = np.asarray(position, dtype=np.float64)[:2].copy()
