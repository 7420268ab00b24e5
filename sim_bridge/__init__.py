"""MuJoCo tasks (``sim_bridge.tasks``) and the sim_bridge node."""
import os

# MuJoCo fixes its OpenGL backend when first imported, and the image tasks render offscreen:
# default to EGL (Mesa runs it on the CPU) before any simulator module can import mujoco. A
# user's explicit choice, e.g. MUJOCO_GL=glfw with a display, wins.
os.environ.setdefault('MUJOCO_GL', 'egl')
