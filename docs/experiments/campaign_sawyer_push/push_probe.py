"""
What a sawyer_push policy does with the puck: does it touch it, how far and which way it moves it.

Usage: python push_probe.py CHECKPOINT EPISODES
One line per episode (env seeds 20000..., apart from `dnce eval`'s): success, the gripper's
closest approach to the puck, how far the puck moved and how far it had to, where it ended, and
the cosine between its move and the move it needed (in the table's plane).
"""
import sys

import numpy as np

from dnce_ros.control.policy import load_actor
from sim_bridge import tasks


def main(checkpoint: str, episodes: int) -> None:
    spec = tasks.get_spec('sawyer_push')
    actor = load_actor(checkpoint, spec)
    env = tasks.make('sawyer_push')
    rows = []
    for episode in range(episodes):
        obs, info = env.reset(seed=20000 + episode)
        start, goal = obs[:7].copy(), obs[7:14].copy()
        closest, success, done = np.inf, info['is_success'], False
        while not done:
            obs, _, terminated, truncated, info = env.step(actor(obs[None])[0])
            closest = min(closest, np.linalg.norm(obs[0:3] - obs[3:6]))
            success = success or info['is_success']
            done = terminated or truncated
        moved, needed = obs[3:6] - start[3:6], goal[3:6] - start[3:6]
        cosine = moved[:2] @ needed[:2] / (np.linalg.norm(moved[:2]) * np.linalg.norm(needed[:2])
                                           + 1e-9)
        rows.append((success, closest, np.linalg.norm(moved), np.linalg.norm(needed),
                     np.linalg.norm(goal[3:6] - obs[3:6]), cosine))
        print(f'episode {episode}: success {int(success)}, closest approach {closest:.3f} m, '
              f'puck moved {rows[-1][2]:.3f} m of {rows[-1][3]:.3f} m needed, ends '
              f'{rows[-1][4]:.3f} m from the goal, cosine {cosine:+.2f}', flush=True)
    print('means:', np.round(np.mean(rows, axis=0), 3))


if __name__ == '__main__':
    main(sys.argv[1], int(sys.argv[2]))
