"""
Sawyer tasks from metaworld (push-v3, bin-picking-v3) with the official 7-d states.

The states and goal samplers follow the official contrastive RL wrappers (``SawyerPush`` and
``SawyerBin`` in google-research contrastive_rl/env_utils.py), ported to metaworld v3.
"""
from __future__ import annotations

import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

from sim_bridge.goal_task import GoalTask
from sim_bridge.tasks import TaskSpec


def make_metaworld(env_name: str):
    """Build a metaworld env with its goal free to move, seeded through its own ``np_random``."""
    env = ALL_V3_ENVIRONMENTS[env_name]()
    # What metaworld's benchmark tasks would set: we own the goal, so nothing is frozen.
    env._partially_observable = False
    env._freeze_rand_vec = False
    env._set_task_called = True
    # Draw reset randomness from env.np_random (seedable) instead of the global np.random.
    env.seeded_rand_vec = True
    return env


class SawyerTask(GoalTask):
    """Shared plumbing: metaworld's physics and resets, our goal, state and success rule."""

    env_name = ''
    # Robot joints of the metaworld Sawyer model (the object's free joint is not one).
    ROBOT_JOINTS = ('right_j0', 'right_j1', 'right_j2', 'right_j3', 'right_j4', 'right_j5',
                    'right_j6', 'r_close', 'l_close')

    def __init__(self, spec: TaskSpec):
        super().__init__(spec)
        self._env = make_metaworld(self.env_name)
        self._configure(self._env)
        model = self._env.model
        self._joint_ids = [model.joint(n).id for n in self.ROBOT_JOINTS]
        self._qpos_adr = model.jnt_qposadr[self._joint_ids]
        self._qvel_adr = model.jnt_dofadr[self._joint_ids]

    def _configure(self, env) -> None:
        """Per-task changes to the metaworld env before its first reset."""

    @property
    def model(self) -> mujoco.MjModel:
        return self._env.model

    @property
    def data(self) -> mujoco.MjData:
        return self._env.data

    def _reset_sim(self, seed):
        if seed is not None:
            self._env.seed(seed)
        self._env.reset()

    def _step_sim(self, action):
        # The physics of SawyerXYZEnv.step without its reward shaping (most of its cost) and
        # without its 500-step limit, which would otherwise raise mid-run on the sim bridge.
        env = self._env
        env.set_xyz_action(action[:3])
        env.do_simulation([action[3], -action[3]], n_frames=env.frame_skip)
        mujoco.mj_forward(env.model, env.data)

    def set_goal_position(self, position):
        super().set_goal_position(position)
        # Keep metaworld's target in step, so its goal site and own diagnostics agree with us.
        self._env._target_pos = self._goal_position.copy()

    def _gripper_open(self) -> float:
        data = self._env.data
        apart = np.linalg.norm(data.site('rightEndEffector').xpos -
                               data.site('leftEndEffector').xpos)
        return float(np.clip(apart / 0.1, 0.0, 1.0))

    def goal_point_position(self):
        return self._env._get_pos_objects().copy()

    def ee_position(self):
        return self._env.tcp_center.copy()

    def object_pose(self):
        # The body's own quaternion (w x y z); push-v3's _get_quat_objects is x y z w.
        return self.goal_point_position(), self._env.data.body('obj').xquat.copy()

    def joint_states(self):
        data = self._env.data
        return list(self.ROBOT_JOINTS), data.qpos[self._qpos_adr].copy(), \
            data.qvel[self._qvel_adr].copy()

    def move_hand(self, tcp_position, steps: int = 40) -> None:
        """Drive the gripper centre to a position through the mocap weld (physics only)."""
        env = self._env
        target = np.asarray(tcp_position, dtype=np.float64)
        for i in range(steps):
            # The mocap holds the hand body, which sits above the finger centre; re-aim at the
            # centre's error so the centre, not the hand, lands on the target.
            if i % 10 == 0:
                env.data.mocap_pos[0] = env.data.mocap_pos[0] + target - env.tcp_center
            env.data.mocap_quat[0] = np.array([1.0, 0.0, 1.0, 0.0])
            env.do_simulation([-1.0, 1.0], env.frame_skip)
        mujoco.mj_forward(env.model, env.data)

    def place_goal_point(self, position, hand_offset=(0.0, -0.05, 0.01)):
        position = np.asarray(position, dtype=np.float64)
        self.move_hand(position + np.asarray(hand_offset))
        # The object goes last so that the hand's approach cannot knock it off the goal.
        self._env._set_obj_xyz(position)

    def close(self):
        self._env.close()


class SawyerPushTask(SawyerTask):
    """push-v3; state [tcp(3), obj(3), gripper_open], goal [target, target, 0.5]."""

    env_name = 'push-v3'

    def _configure(self, env):
        # The official goal box: x in [-0.1, 0.1], y in [0.5, 0.9] (entries 3, 4 of the
        # reset space are the goal's x, y). push-v3 keeps the puck >= 0.15 m from it.
        env._random_reset_space.low[3:5] = (-0.1, 0.5)
        env._random_reset_space.high[3:5] = (0.1, 0.9)

    def _state(self):
        return np.concatenate([self._env.tcp_center, self._env._get_pos_objects(),
                               [self._gripper_open()]])

    def _sample_goal_position(self):
        return np.asarray(self._env._target_pos, dtype=np.float64).copy()


class SawyerBinTask(SawyerTask):
    """bin-picking-v3; state [hand(3), gripper_open, obj(3)], goal [goal+3cm, 0.4, goal]."""

    env_name = 'bin-picking-v3'

    def _state(self):
        return np.concatenate([self._env.get_endeff_pos(), [self._gripper_open()],
                               self._env._get_pos_objects()])

    def _sample_goal_position(self):
        # Official SawyerBin.reset: somewhere on the segment from the block to (around) the
        # goal bin, at a height the block only reaches when carried.
        rng = self.np_random
        bin_goal = self._env.data.body('bin_goal').xpos + rng.uniform(-0.05, 0.05, 3)
        t = rng.random()
        goal = t * bin_goal + (1.0 - t) * self._env._get_pos_objects()
        goal[2] = rng.uniform(0.03, 0.12)
        return goal

    def place_goal_point(self, position):
        # Fingers around the block, which puts the hand ~3 cm above it as in the goal layout.
        super().place_goal_point(position, hand_offset=(0.0, 0.0, 0.0))
