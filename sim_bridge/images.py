"""
Image tasks: the state tasks seen through a 64x64 RGB camera (paper App. E.2, Table 2).

Observation = [state render, goal render] stacked on channels, (64, 64, 6) uint8. The goal
render is the scene with the goal point placed at the goal: the sim state is saved, the
robot/object are moved there, the frame is rendered and the state is restored bit for bit, so
an image task follows exactly the trajectory of its state task. The state vector behind the
image stays available (``state_vector()``) for success and for the sim bridge.

Rendering is offscreen OpenGL; on machines without a display that means ``MUJOCO_GL=egl``
(Mesa's EGL runs on the CPU), which must be set before MuJoCo is first imported; importing
``sim_bridge`` defaults it to egl.
"""
from __future__ import annotations

import atexit
import os
import weakref

import gymnasium as gym
import mujoco
import numpy as np

from sim_bridge.fetch import FetchPushTask, FetchReachTask
from sim_bridge.sawyer import SawyerPushTask
# RenderingUnavailable lives in the MuJoCo-free registry so that nodes can catch it.
from sim_bridge.goal_task import GoalTask
from sim_bridge.tasks import RenderingUnavailable, TaskSpec, get_spec

_RENDERERS: weakref.WeakSet = weakref.WeakSet()


def _close_renderers():
    for renderer in list(_RENDERERS):
        renderer.close()


def _track(renderer: 'FrameRenderer') -> None:
    # Contexts still open at exit print tracebacks once EGL has been terminated. MuJoCo
    # registers that termination with atexit on its first context, so registering our
    # closer after it makes ours run first (atexit is last-in, first-out).
    if not _RENDERERS:
        atexit.unregister(_close_renderers)
        atexit.register(_close_renderers)
    _RENDERERS.add(renderer)


def _gl_advice() -> str:
    context = getattr(mujoco.gl_context, 'GLContext', None)
    backend = context.__module__.rsplit('.', 1)[-1] if context else 'no'
    return (f'MuJoCo uses the {backend} OpenGL backend (it reads MUJOCO_GL when first imported; '
            f'MUJOCO_GL is now {os.environ.get("MUJOCO_GL")!r}). Image tasks render offscreen: '
            'set MUJOCO_GL=egl before starting Python and install the Mesa EGL library '
            '(Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri; '
            'Fedora: dnf install mesa-libEGL mesa-dri-drivers)')


class FrameRenderer:
    """A fixed free camera rendering one model's scene to small RGB frames."""

    def __init__(self, task_name: str, model: mujoco.MjModel, shape, lookat, distance: float,
                 azimuth: float, elevation: float, flags: dict | None = None):
        height, width, _ = shape
        self._flags = {getattr(mujoco.mjtRndFlag, f'mjRND_{k}'): v
                       for k, v in (flags or {}).items()}
        self._renderer = mujoco.Renderer.__new__(mujoco.Renderer)
        try:
            self._renderer.__init__(model, height=height, width=width)
        except Exception as error:  # the GL stack reports failures in many exception types
            # A half-built Renderer's __del__ raises again; finish it so the error shows once.
            for attr in ('_gl_context', '_mjr_context'):
                if not hasattr(self._renderer, attr):
                    setattr(self._renderer, attr, None)
            self._renderer = None
            raise RenderingUnavailable(
                f'{task_name}: cannot create an offscreen OpenGL context '
                f'({type(error).__name__}: {error}); {_gl_advice()}') from None
        _track(self)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = lookat
        self.camera.distance = distance
        self.camera.azimuth = azimuth
        self.camera.elevation = elevation
        # Sites (goal markers, grip points) are hidden: the goal is shown only by its render.
        self.option = mujoco.MjvOption()
        self.option.sitegroup[:] = 0

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.camera, scene_option=self.option)
        for flag, value in self._flags.items():
            self._renderer.scene.flags[flag] = value
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class ImageTask(GoalTask):
    """A state task (``vector_cls``) observed through a camera; the goal is a render too."""

    vector_cls: type[GoalTask]
    # Free-camera placement (lookat, distance, azimuth, elevation).
    camera: tuple = ()
    # mjtRndFlag overrides (without the mjRND_ prefix) for the offscreen scene.
    scene_flags: dict = {}

    def __init__(self, spec: TaskSpec, **kwargs):
        super().__init__(spec)
        self.observation_space = gym.spaces.Box(0, 255, spec.obs_shape, dtype=np.uint8)
        self.task = self.vector_cls(get_spec(spec.vector_task), **kwargs)
        self._hide_decorations(self.task.model)
        self._frames = FrameRenderer(spec.name, self.task.model, spec.image_shape, *self.camera,
                                     flags=self.scene_flags)
        self._goal_image = np.zeros(spec.image_shape, dtype=np.uint8)
        # How far the goal render's goal point was from the goal (metres): a check on it.
        self.goal_render_error = float('nan')

    def _hide_decorations(self, model: mujoco.MjModel) -> None:
        """Make purely visual helpers invisible (rgba only: the physics does not see it)."""

    def render_state(self) -> np.ndarray:
        return self._frames.render(self.task.data)

    def render_goal(self, position) -> np.ndarray:
        """Render the scene with the goal point placed at ``position``; the sim is unchanged."""
        model, data = self.task.model, self.task.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        saved = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, saved, spec)
        try:
            self.task.place_goal_point(position)
            self.goal_render_error = float(np.linalg.norm(
                self.task.goal_point_position() - np.asarray(position, dtype=np.float64)))
            return self._frames.render(data)
        finally:
            mujoco.mj_setState(model, data, saved, spec)
            mujoco.mj_forward(model, data)
            # mj_forward refreshes the solver's warm start too; restoring the state once more
            # keeps the next step bit-identical to a run that never rendered a goal.
            mujoco.mj_setState(model, data, saved, spec)

    @property
    def goal_image(self) -> np.ndarray:
        return self._goal_image.copy()

    # -- GoalTask hooks: the state task does the physics ----------------------------------
    def _reset_sim(self, seed):
        # Seed the inner task's generator too (goal samplers that use it, e.g. sawyer_bin).
        self.task.np_random = self.np_random
        self.task._reset_sim(seed)

    def _step_sim(self, action):
        self.task._step_sim(action)

    def _state(self):
        return self.render_state()

    def state_vector(self):
        return self.task._state()

    def _sample_goal_position(self):
        return self.task._sample_goal_position()

    def set_goal_position(self, position):
        super().set_goal_position(position)
        self.task.set_goal_position(self._goal_position)
        self._goal_image = self.render_goal(self._goal_position)

    def goal_point_position(self):
        return self.task.goal_point_position()

    def ee_position(self):
        return self.task.ee_position()

    def joint_states(self):
        return self.task.joint_states()

    def object_pose(self):
        return self.task.object_pose()

    def place_goal_point(self, position):
        self.task.place_goal_point(position)

    def observation(self):
        return np.concatenate([self.render_state(), self._goal_image], axis=-1)

    def close(self):
        self._frames.close()
        self.task.close()


class _FetchImageTask(ImageTask):
    def _hide_decorations(self, model):
        # Geoms 1-4 draw the mocap target as a green dot with 2 m axis lines through it (the
        # official image envs hide these 'lasers' too); they have no collisions.
        model.geom_rgba[1:5, 3] = 0.0


class FetchReachImageTask(_FetchImageTask):
    vector_cls = FetchReachTask
    # The official FetchReachImage view (from the front, 30 degrees down), re-centred and
    # pulled back so the whole goal box (pixels 18-54 x 14-51) is in frame.
    camera = ((1.3, 0.75, 0.5), 0.9, 180.0, -30.0)


class FetchPushImageTask(_FetchImageTask):
    vector_cls = FetchPushTask
    # The official FetchPushImage 'camera2' (from the side), re-centred on the goal box and
    # tilted to 50 degrees so the whole box (pixels 20-52 x 21-45) is in frame.
    camera = ((1.34, 0.75, 0.42), 0.85, 90.0, -50.0)


class SawyerPushImageTask(ImageTask):
    vector_cls = SawyerPushTask
    # From the far end of the table, looking back at the robot: the hand pushes from the robot
    # side, so the puck is never behind it, and the goal box (x in [-0.1, 0.1], y in
    # [0.5, 0.9]) spans pixels 19-49 vertically.
    camera = ((0.0, 0.7, 0.0), 0.85, -90.0, -55.0)
    # Three lights' shadow maps cost ~70 ms a frame on Mesa's CPU renderer (5 ms without).
    scene_flags = {'SHADOW': 0, 'REFLECTION': 0}
