"""
Top-down 2-D frames of the tasks without a MuJoCo scene, for ``dnce demo --record``.

``MazeScene`` draws maze2d_stochastic: walls as filled cells, the goal as a translucent green
disc of the success radius around a solid dot, the agent as a dot with a short trail of its
last positions (x along columns, y along rows, row 0 at the top, as sim_bridge.maze draws
it). ``GraphScene`` draws a toy MDP as its graph: the states as labelled circles at their
nodes (y up, as in paper Fig. 1), an arrow per possible transition with its probability
where space allows, the current state filled, the goal state ringed green and the transition
just taken drawn in orange.

Both draw with numpy and PIL only (no matplotlib, no OpenGL), well under a millisecond a
frame, and share the interface of ``sim_bridge.recording.MujocoScene``: ``preferred_size``,
``frame_s``, ``render()`` and ``close()``.
"""
from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw, ImageFont

PAGE = (255, 255, 255)
FLOOR = (244, 241, 234)
WALL = (62, 66, 76)
GREEN = (34, 160, 64)
AGENT = (32, 96, 214)
TRAIL = (126, 160, 232)
TAKEN = (236, 128, 20)
INK = (40, 40, 46)
FAINT = (150, 150, 156)
GOAL_ALPHA = 0.3
HEADER_PX = 16
HEADER_MIN_HEIGHT = 120  # smaller frames have no room for the header line


def _font(size: int):
    try:
        return ImageFont.load_default(size)
    except TypeError:  # Pillow < 10.1: one bitmap font, one size
        return ImageFont.load_default()


class _Scene:
    """The shared parts: header line, page layout, goal blending."""

    def __init__(self, env, spec, size):
        self.env, self.spec = env, spec
        self.height, self.width = int(size[0]), int(size[1])
        self.header = HEADER_PX if self.height >= HEADER_MIN_HEIGHT else 0
        self.font = _font(HEADER_PX - 4)

    def _header(self, draw: ImageDraw.ImageDraw, *parts: str) -> None:
        """Write the header line: as many leading parts as fit, the task name dropped first."""
        if not self.header:
            return
        success = self.env.is_success()
        parts = (self.spec.name, *parts, *(('goal reached',) if success else ()))
        for first in range(len(parts)):
            text = '   '.join(parts[first:])
            if draw.textlength(text, font=self.font) <= self.width - 8:
                break
        draw.text((4, self.header // 2), text, fill=GREEN if success else INK, font=self.font,
                  anchor='lm')

    def close(self) -> None:
        pass


class MazeScene(_Scene):
    """maze2d_stochastic from above: walls, goal disc, agent and its trail."""

    CELL_PX = 20
    MARGIN_PX = 6
    TRAIL_STEPS = 12
    frame_s = 0.12  # the maze's control period is 1 s; a GIF at that pace drags

    @classmethod
    def preferred_size(cls, spec) -> tuple[int, int]:
        width, height = (int(round(v)) for v in spec.goal_high[:2])
        return (height * cls.CELL_PX + 2 * cls.MARGIN_PX + HEADER_PX,
                width * cls.CELL_PX + 2 * cls.MARGIN_PX)

    def __init__(self, env, spec, size):
        super().__init__(env, spec, size)
        maze = env.maze
        self.walls = maze.walls
        rows, cols = self.walls.shape
        margin = self.MARGIN_PX if min(self.height, self.width) >= 100 else 1
        self.cell = max(1, min((self.width - 2 * margin) // cols,
                               (self.height - self.header - 2 * margin) // rows))
        self.origin = ((self.width - cols * self.cell) // 2,
                       self.header + (self.height - self.header - rows * self.cell) // 2)
        self.background = self._draw_background()
        self._goal_key = None
        self._with_goal = self.background
        self.trail: list[tuple[float, float]] = []

    def pixel(self, x: float, y: float) -> tuple[float, float]:
        """Pixel (column, row) of the maze point (x, y)."""
        return self.origin[0] + x * self.cell, self.origin[1] + y * self.cell

    def _draw_background(self) -> np.ndarray:
        rows, cols = self.walls.shape
        frame = np.empty((self.height, self.width, 3), dtype=np.uint8)
        frame[:] = PAGE
        x0, y0 = self.origin
        frame[y0:y0 + rows * self.cell, x0:x0 + cols * self.cell] = FLOOR
        for row, col in np.argwhere(self.walls):
            top, left = y0 + row * self.cell, x0 + col * self.cell
            frame[top:top + self.cell, left:left + self.cell] = WALL
        if x0 >= 2 and y0 - self.header >= 2:  # the map's edge blocks too: a wall-coloured rim
            image = Image.fromarray(frame)
            ImageDraw.Draw(image).rectangle(
                (x0 - 2, y0 - 2, x0 + cols * self.cell + 1, y0 + rows * self.cell + 1),
                outline=WALL, width=2)
            frame = np.asarray(image).copy()
        return frame

    def _background_with_goal(self) -> np.ndarray:
        goal = tuple(float(v) for v in self.env.goal_position[:2])
        if goal != self._goal_key:
            gx, gy = self.pixel(*goal)
            rows, cols = np.ogrid[:self.height, :self.width]
            inside = ((cols + 0.5 - gx) ** 2 + (rows + 0.5 - gy) ** 2
                      <= (self.spec.success_threshold * self.cell) ** 2)
            frame = self.background.copy()
            frame[inside] = (frame[inside] * (1 - GOAL_ALPHA)
                             + np.array(GREEN) * GOAL_ALPHA).astype(np.uint8)
            self._goal_key, self._with_goal = goal, frame
        return self._with_goal

    def render(self) -> np.ndarray:
        position = tuple(float(v) for v in self.env.maze.position)
        if self.env.steps_taken == 0:
            self.trail = []  # a new episode (or a new goal before its first step)
        self.trail = (self.trail + [position])[-self.TRAIL_STEPS:]
        image = Image.fromarray(self._background_with_goal())
        draw = ImageDraw.Draw(image)
        goal = self.pixel(*self.env.goal_position[:2])
        dot = max(1.5, 0.14 * self.cell)
        draw.ellipse((goal[0] - dot, goal[1] - dot, goal[0] + dot, goal[1] + dot), fill=GREEN)
        if len(self.trail) > 1:
            draw.line([self.pixel(*p) for p in self.trail], fill=TRAIL,
                      width=max(1, self.cell // 6), joint='curve')
        x, y = self.pixel(*position)
        r = max(1.5, 0.26 * self.cell)
        draw.ellipse((x - r, y - r, x + r, y + r), fill=AGENT,
                     outline=INK if self.cell >= 8 else None)
        self._header(draw, f'step {self.env.steps_taken}',
                     f'distance {self.env.goal_distance():.1f}')
        return np.asarray(image).copy()


class GraphScene(_Scene):
    """A toy MDP as its graph: states, transitions with probabilities, current and goal state."""

    UNIT_PX = 84
    PAD = 0.5    # world units around the outermost nodes
    NODE_R = 0.2
    frame_s = 0.6

    @classmethod
    def preferred_size(cls, spec) -> tuple[int, int]:
        nodes = np.asarray(spec.goal_nodes)[:, :2]
        width, height = nodes.max(0) - nodes.min(0) + 2 * cls.PAD
        return int(round(height * cls.UNIT_PX)) + HEADER_PX, int(round(width * cls.UNIT_PX))

    def __init__(self, env, spec, size):
        super().__init__(env, spec, size)
        self.nodes = np.asarray(spec.goal_nodes, dtype=np.float64)[:, :2]
        low, high = self.nodes.min(0) - self.PAD, self.nodes.max(0) + self.PAD
        self.scale = min(self.width / (high[0] - low[0]),
                         (self.height - self.header) / (high[1] - low[1]))
        centre = (low + high) / 2
        self.centre_px = (self.width / 2, self.header + (self.height - self.header) / 2)
        self.centre = centre
        self.node_px = [self.pixel(*p) for p in self.nodes]
        self.radius = max(3.0, self.NODE_R * self.scale)
        self.show_labels = self.scale >= 50
        self.label_font = _font(max(9, int(self.radius * 0.8)))
        self.edge_font = _font(max(9, int(self.radius * 0.65)))
        self.edges = self._edges(env.transition_matrix, spec.action_labels)
        self.background = self._draw_background()
        self.previous: int | None = None

    def pixel(self, x: float, y: float) -> tuple[float, float]:
        """Pixel (column, row) of the world point (x, y); y points up."""
        return (self.centre_px[0] + (x - self.centre[0]) * self.scale,
                self.centre_px[1] - (y - self.centre[1]) * self.scale)

    @staticmethod
    def _edges(table: np.ndarray, action_labels) -> dict[tuple[int, int], str]:
        """(from, to) -> label, for every transition to another state."""
        n_states, n_actions, _ = table.shape
        edges = {}
        for s in range(n_states):
            for t in range(n_states):
                probs = table[s, :, t]
                if t == s or not probs.any():
                    continue
                if n_actions == 1 or np.all(probs == probs[0]):
                    edges[s, t] = f'{probs[0]:.2g}'
                else:
                    edges[s, t] = ', '.join(f'{action_labels[a]}: {probs[a]:.2g}'
                                            for a in range(n_actions) if probs[a] > 0)
        return edges

    def _ends(self, s: int, t: int) -> tuple[tuple[float, float], tuple[float, float]]:
        (x0, y0), (x1, y1) = self.node_px[s], self.node_px[t]
        length = math.hypot(x1 - x0, y1 - y0) or 1.0
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        gap = self.radius + 2
        return (x0 + ux * gap, y0 + uy * gap), (x1 - ux * (gap + 4), y1 - uy * (gap + 4))

    def _arrow(self, draw, s: int, t: int, colour, width: int) -> None:
        (x0, y0), (x1, y1) = self._ends(s, t)
        draw.line((x0, y0, x1, y1), fill=colour, width=width)
        ux, uy = x1 - x0, y1 - y0
        length = math.hypot(ux, uy) or 1.0
        ux, uy = ux / length, uy / length
        head = max(4.0, self.radius * 0.5)
        tip = (x1 + ux * 4, y1 + uy * 4)
        base = (tip[0] - ux * head, tip[1] - uy * head)
        side = (-uy * head * 0.5, ux * head * 0.5)  # half the head's width, across the edge
        draw.polygon([tip, (base[0] + side[0], base[1] + side[1]),
                      (base[0] - side[0], base[1] - side[1])], fill=colour)

    def _draw_background(self) -> Image.Image:
        image = Image.new('RGB', (self.width, self.height), PAGE)
        draw = ImageDraw.Draw(image)
        width = max(1, int(self.radius / 8))
        for s, t in self.edges:
            self._arrow(draw, s, t, FAINT, width)
        if self.show_labels:
            centre = np.mean(self.node_px, axis=0)
            for (s, t), text in self.edges.items():
                (x0, y0), (x1, y1) = self.node_px[s], self.node_px[t]
                mx, my = (x0 + x1) / 2, (y0 + y1) / 2
                length = math.hypot(x1 - x0, y1 - y0) or 1.0
                nx, ny = -(y1 - y0) / length, (x1 - x0) / length
                away = (mx - centre[0]) * nx + (my - centre[1]) * ny
                if away < -1e-6 or (abs(away) <= 1e-6 and ny > 0):
                    nx, ny = -nx, -ny  # the side away from the graph's centre (ties: above)
                offset = self.radius * 0.75
                box = draw.textbbox((mx + nx * offset, my + ny * offset), text,
                                    font=self.edge_font, anchor='mm')
                draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=PAGE)
                draw.text((mx + nx * offset, my + ny * offset), text, fill=INK,
                          font=self.edge_font, anchor='mm')
        return image

    def render(self) -> np.ndarray:
        state, goal = self.env.state, self.spec.nearest_node(self.env.goal_position)
        taken = self.previous if self.env.steps_taken > 0 else None
        self.previous = state
        image = self.background.copy()
        draw = ImageDraw.Draw(image)
        if taken is not None and (taken, state) in self.edges:
            self._arrow(draw, taken, state, TAKEN, max(2, int(self.radius / 5)))
        r = self.radius
        for index, (x, y) in enumerate(self.node_px):
            current = index == state
            if index == goal:
                ring = r + max(2.0, r * 0.3)
                draw.ellipse((x - ring, y - ring, x + ring, y + ring), outline=GREEN,
                             width=max(2, int(r / 5)))
            draw.ellipse((x - r, y - r, x + r, y + r), fill=AGENT if current else PAGE,
                         outline=INK, width=max(1, int(r / 10)))
            if self.show_labels:
                draw.text((x, y), self.spec.state_labels[index], font=self.label_font,
                          fill=PAGE if current else INK, anchor='mm')
        self._header(draw, f'p = {self.env.p:g}', f'step {self.env.steps_taken}')
        return np.asarray(image).copy()
