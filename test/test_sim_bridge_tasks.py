"""
sim_bridge serves every task family over real DDS (loopback), one process per family.

The ROS-free tests check what the bridge publishes for all ten tasks through ``SimSession``;
the DDS tests start ``sim_bridge`` as a separate process for one task of each family (Fetch
state, Fetch image, Sawyer, maze, toy) and check its topics from this process.
"""
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import torch
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState

from sim_bridge import wire
from dnce_ros.orchestration.demo import DemoClient, run_goals, wait_for_graph
from dnce_ros.control.policy import GoalReachingPolicy, StampPairer, load_actor
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
from sim_bridge import tasks
from sim_bridge.session import SimSession
from training import checkpoint
from training.networks import TanhGaussianActor

ROOT = str(Path(__file__).resolve().parent.parent)
# Joint-name prefixes of each model (the robot's real joints) and the state labels that hold
# the object's position.
JOINTS = {'fetch': ('robot0:',), 'sawyer': ('right_j', 'r_close', 'l_close'),
          'maze2d': ('agent_',), 'toy': ('state',)}
OBJECT_LABELS = {'fetch_push': 'block_x', 'sawyer_push': 'obj_x', 'sawyer_bin': 'obj_x'}


def _family(name):
    return name.split('_')[0]


def _object_index(spec):
    vector = spec.vector_task or spec.name
    return spec.state_labels.index(OBJECT_LABELS[vector]) if vector in OBJECT_LABELS else None


def _inside_goal(spec):
    """Return a goal in the middle of the goal space (a state's point for the toy MDPs)."""
    if spec.goal_nodes:
        return np.array(spec.goal_nodes[1])  # s2: not reachable from s1 in one a1 step
    if spec.name == 'maze2d_stochastic':
        return np.array([1.5, 1.5, 0.0])  # a free cell
    return (np.array(spec.goal_low) + np.array(spec.goal_high)) / 2


# -- ROS-free: what the bridge publishes, for every task -------------------------------------
@pytest.mark.parametrize('name', tasks.TASKS)
def test_session_serves_the_state_vector_joints_object_and_images(name):
    spec = tasks.get_spec(name)
    session = SimSession(name, seed=1)
    goal = _inside_goal(spec)
    session.set_goal(goal)
    state = session.state()
    assert state.shape == (len(spec.state_labels),) and state.dtype.kind == 'f'
    np.testing.assert_array_equal(state, session.env.state_vector())
    names, positions, velocities = session.env.joint_states()
    assert names and all(n.startswith(JOINTS[_family(name)]) for n in names), names
    assert len(names) == len(positions) == len(velocities)
    pose = session.env.object_pose()
    index = _object_index(spec)
    assert (pose is None) == (index is None)
    if pose is not None:
        position, quaternion = pose
        np.testing.assert_allclose(position, state[index:index + 3])
        assert np.linalg.norm(quaternion) == pytest.approx(1.0)
    if spec.is_image:
        obs = session.env.observation()
        assert session.image().shape == spec.image_shape and session.image().dtype == np.uint8
        np.testing.assert_array_equal(session.image(), obs[..., :3])
        np.testing.assert_array_equal(session.goal_image(), obs[..., 3:])
        assert not np.array_equal(session.goal_image(), session.image())
    else:
        np.testing.assert_array_equal(session.env.observation()[spec.state_dim:],
                                      spec.goal_from_position(goal))
    session.step(np.zeros(spec.action_dim))
    assert session.state().shape == state.shape
    session.env.close()


@pytest.mark.parametrize('name', tasks.TASKS)
def test_goal_outside_the_goal_space_names_the_bounds(name):
    spec = tasks.get_spec(name)
    far = np.array(spec.goal_high) + [1.0, 0.0, 0.0]
    problem = spec.goal_position_problem(far)
    assert problem.startswith('goal outside the goal space: x=')
    assert spec.goal_space_text() in problem
    for axis, lo, hi in list(zip('xyz', spec.goal_low, spec.goal_high))[:spec.position_dims]:
        assert f'{axis} in [{lo:.3f}, {hi:.3f}]' in problem


def test_stamp_pairer_pairs_in_either_order():
    pairer = StampPairer(keep=2)
    image = np.zeros((2, 2, 3), np.uint8)
    assert pairer.add_observation(1) is None
    assert pairer.add_image(1, image)           # the waiting observation is answered now
    assert pairer.add_observation(1) is image    # a re-sent observation: the frame is kept
    assert not pairer.add_image(2, image)
    assert pairer.add_observation(2) is image
    pairer.add_image(3, image)
    pairer.add_image(4, image)
    assert pairer.add_observation(1) is None     # only the latest two frames are kept


def _write_image_actor(path, task='fetch_reach_image'):
    spec = tasks.get_spec(task)
    torch.manual_seed(0)
    actor = TanhGaussianActor(spec.obs_dim, spec.action_dim, (32,), spec.image_shape)
    checkpoint.save(path, {'actor': actor}, {}, {'task': task, 'config': {'hidden': [32]}})
    return actor


def test_image_policy_acts_on_the_envs_observation(tmp_path):
    spec = tasks.get_spec('fetch_reach_image')
    net = _write_image_actor(tmp_path / 'a.safetensors')
    policy = GoalReachingPolicy(spec, load_actor(tmp_path / 'a.safetensors', spec, 'cpu'))
    env = tasks.make('fetch_reach_image')
    obs, _ = env.reset(seed=0)
    policy.set_goal_position(env.goal_position)   # checks the bounds only
    assert policy.goal is None
    policy.set_goal_image(env.goal_image)
    with pytest.raises(ValueError, match='expected'):
        policy.set_goal_image(np.zeros((32, 32, 3)))
    np.testing.assert_array_equal(policy.observation(obs[..., :3]), obs)
    with torch.no_grad():
        expected = net.mode(torch.as_tensor(obs[None], dtype=torch.float32))[0].numpy()
    np.testing.assert_allclose(policy.act(obs[..., :3]), expected, atol=1e-6)
    env.close()


# -- over DDS ---------------------------------------------------------------------------------
@pytest.fixture
def ros():
    rclpy.init()
    yield
    rclpy.try_shutdown()


class Watcher(Node):
    """Records everything sim_bridge publishes, keyed by stamp where it pairs."""

    def __init__(self):
        super().__init__('watcher')
        self.goal_pub = self.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        self.act_pub = self.create_publisher(JointState, 'action', wire.CONTROL_QOS)
        self.observations, self.joints, self.clock = [], [], []
        self.objects, self.images, self.goal_images = {}, {}, []
        key = wire.stamp_key
        sub = self.create_subscription
        sub(JointState, 'observation', self.observations.append, wire.CONTROL_QOS)
        sub(JointState, 'joint_states', self.joints.append, wire.STATE_QOS)
        sub(Clock, 'clock', lambda m: self.clock.append(key(m.clock)), wire.STATE_QOS)
        sub(PoseStamped, 'object_pose',
            lambda m: self.objects.__setitem__(key(m.header.stamp), m), wire.STATE_QOS)
        sub(Image, 'camera/image_raw',
            lambda m: self.images.__setitem__(key(m.header.stamp), m), wire.STATE_QOS)
        sub(Image, 'goal_image', self.goal_images.append, wire.GOAL_QOS)

    def spin(self, seconds):
        rclpy.spin_once(self, timeout_sec=seconds)

    def settle(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.spin(0.02)

    def stamps(self):
        return sorted({wire.stamp_key(o.header.stamp) for o in self.observations})


FAMILIES = ['fetch_push', 'fetch_push_image', 'sawyer_push', 'maze2d_stochastic', 'toy_trap']


@pytest.mark.dds
@pytest.mark.parametrize('name', FAMILIES)
def test_sim_bridge_serves_the_task_over_dds(name, tmp_path, ros):
    spec = tasks.get_spec(name)
    env = ros_environment()
    with ProcessGroup() as group:
        sim = group.start('sim_bridge', {'task': name, 'seed': 3, 'end_on_success': False},
                          env=env, log_dir=tmp_path)
        probe = Watcher()
        wait_until(lambda: probe.count_subscribers('goal') >= 1
                   and probe.count_publishers('observation') >= 1
                   and probe.count_subscribers('action') >= 1, 60.0, probe.spin, group,
                   'sim_bridge')
        # Outside the goal space: refused (the log names the bounds), no episode starts.
        far = np.array(spec.goal_high) + [1.0, 0.0, 0.0]
        probe.goal_pub.publish(wire.pose_message(far, wire.time_from_seconds(0)))
        probe.settle(0.5)
        assert not probe.observations and not probe.goal_images
        goal = _inside_goal(spec)
        probe.goal_pub.publish(wire.pose_message(goal, wire.time_from_seconds(0)))
        wait_until(lambda: probe.observations and probe.joints, 20.0, probe.spin, group,
                   'the first observation')
        first = probe.observations[0]
        t0 = wire.stamp_key(first.header.stamp)
        assert list(first.name) == list(spec.state_labels)
        assert len(first.position) == len(spec.state_labels)
        names = list(probe.joints[-1].name)
        assert names and all(n.startswith(JOINTS[_family(name)]) for n in names), names
        index = _object_index(spec)
        if index is not None:
            wait_until(lambda: t0 in probe.objects, 5.0, probe.spin, group, 'object_pose')
            pose = probe.objects[t0]
            assert pose.header.frame_id == 'world'
            p = pose.pose.position
            np.testing.assert_allclose([p.x, p.y, p.z], first.position[index:index + 3],
                                       atol=1e-9)
        else:
            assert probe.count_publishers('object_pose') == 0
        if spec.is_image:
            wait_until(lambda: t0 in probe.images and probe.goal_images, 5.0, probe.spin,
                       group, 'camera/image_raw and goal_image')
            camera = probe.images[t0]   # the frame of the observation's stamp
            assert (camera.height, camera.width, camera.encoding) == (64, 64, 'rgb8')
            goal_image = probe.goal_images[-1]
            assert (goal_image.height, goal_image.width, goal_image.encoding) == \
                (64, 64, 'rgb8')
            assert bytes(goal_image.data) != bytes(camera.data)
        else:
            assert probe.count_publishers('camera/image_raw') == 0

        # Lockstep: one step per action whose stamp matches the latest observation.
        action = np.zeros(spec.action_dim)
        action[0] = 1.0
        labels = spec.action_labels
        probe.act_pub.publish(wire.vector_message(action, labels, first.header.stamp))
        t1 = t0 + round(spec.control_dt * 1e9)
        wait_until(lambda: t1 in probe.stamps(), 10.0, probe.spin, group, 'the step')
        # The same stamp again, and a stamp never sent: neither may step.
        probe.act_pub.publish(wire.vector_message(action, labels, first.header.stamp))
        probe.act_pub.publish(wire.vector_message(action, labels,
                                                  wire.time_from_seconds(99.0)))
        probe.settle(0.6)   # > resend_period: the unanswered observation is re-sent
        assert probe.stamps() == [t0, t1]
        assert max(probe.clock) == t1
        if spec.is_image:
            assert t1 in probe.images
        assert sim.alive()
        probe.destroy_node()
    log = sim.log_tail(200)
    warnings = [line for line in log.splitlines() if 'goal rejected' in line]
    assert len(warnings) == 1 and spec.goal_space_text() in warnings[0], log


@pytest.mark.dds
def test_policy_node_answers_image_observations_by_stamp(tmp_path, ros):
    task = 'fetch_reach_image'
    path = tmp_path / 'image_actor.safetensors'
    _write_image_actor(path, task)
    env = dict(ros_environment(), OMP_NUM_THREADS='1')
    with ProcessGroup() as group:
        group.start('sim_bridge', {'task': task, 'seed': 2, 'max_episode_steps': 4,
                                   'end_on_success': False}, env=env,
                    log_dir=tmp_path)
        policy = group.start('policy_node', {'task': task, 'checkpoint': str(path)}, env=env,
                             log_dir=tmp_path)
        client = DemoClient()
        try:
            wait_for_graph(client, group)
            wait_until(lambda: client.count_subscribers('camera/image_raw') >= 1
                       and client.count_subscribers('goal_image') >= 1, 30.0,
                       client.spin_for, group, 'policy_node to subscribe to the images')
            spec = tasks.get_spec(task)
            goal = (np.array(spec.goal_low) + np.array(spec.goal_high)) / 2
            results = run_goals(client, group, np.array([goal, goal + 0.05]),
                                episode_timeout=60.0)
        finally:
            client.destroy_node()
        assert policy.alive()
    # Each episode ran its 4 steps on actions stamped with the observation they answered.
    assert [r['steps'] for r in results] == [4, 4], results
    # Actions were paired with observations by stamp (the count can fall short of 8: an
    # action may reach this client before the observation it answers).
    assert client.latencies_ns


def test_sim_bridge_without_rendering_exits_with_one_line():
    env = {k: v for k, v in ros_environment().items()
           if k not in ('DISPLAY', 'WAYLAND_DISPLAY')}
    env['MUJOCO_GL'] = 'glfw'
    try:
        proc = subprocess.run([sys.executable, '-m', 'sim_bridge.node', '--ros-args', '-p',
                               'task:=fetch_reach_image'], env=env, capture_output=True,
                              text=True, timeout=60, cwd=ROOT)
    except subprocess.TimeoutExpired:
        pytest.skip('glfw found a display here: sim_bridge ran')
    if 'OpenGL' not in proc.stderr:
        pytest.skip('glfw found a display here')
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.startswith('sim_bridge:')]
    assert len(lines) == 1 and 'MUJOCO_GL=egl' in lines[0], proc.stderr
    assert 'Traceback' not in proc.stderr, proc.stderr
