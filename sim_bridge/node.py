"""
sim_bridge: steps a MuJoCo task and speaks ROS 2.

Lockstep mode (default): one env step per action, and only for the action whose stamp equals
the latest observation's stamp, so every (s, a, s') pairs exactly and nothing depends on wall
time; sim time goes out on ``clock``. An unanswered observation is re-sent every
``resend_period`` seconds (same stamp), so a policy that subscribes late cannot stall it.
When a step ends the episode, its terminal state s_T goes out on ``observation`` with the
stamp of the ``episode_end`` (not waited on; an answer to it is ignored), and the next episode
starts one control step later, so stamps never repeat.
Real-time mode: the env steps at ``rate`` Hz and holds the last action.

Every task publishes ``joint_states`` and ``ee_pose``; object tasks also ``object_pose``; image
tasks also ``camera/image_raw`` (published just before the observation, with its stamp) and
``goal_image`` (latched, the render of the current goal). ``observation`` is always the state
vector, also for image tasks.
"""
from __future__ import annotations

import sys

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from std_srvs.srv import Trigger

from sim_bridge import wire
from sim_bridge.problem_log import ProblemLog
from sim_bridge.session import SimSession
from sim_bridge.tasks import get_spec, RenderingUnavailable


def _describe(text: str, read_only: bool = True) -> ParameterDescriptor:
    return ParameterDescriptor(description=text, read_only=read_only)


class SimBridgeNode(Node):
    def __init__(self):
        super().__init__('sim_bridge')
        p = self.declare_parameter
        task = p('task', 'fetch_reach', _describe('Task name from sim_bridge.tasks.TASKS.')).value
        self.mode = p('mode', 'lockstep', _describe(
            "'lockstep': one step per matching action; 'realtime': fixed rate, last action "
            'held.')).value
        rate = p('rate', 0.0, _describe('Real-time step rate in Hz; 0 = 1 / control_dt of the '
                                        'task.')).value
        seed = p('seed', 0, _describe('Seed of the first reset; reset n uses seed + n.')).value
        max_steps = p('max_episode_steps', 0, _describe(
            'Time limit in steps; 0 = the task episode length.')).value
        end_on_success = p('end_on_success', True, _describe(
            'End the episode as soon as the goal is reached.')).value
        auto_reset = p('auto_reset', False, _describe(
            'Reset after each episode (training); otherwise hold until a goal or reset.')).value
        sample_goals = p('sample_goals', False, _describe(
            'Sample a goal at every reset and publish it on goal.')).value
        self.resend_period = p('resend_period', 0.2, _describe(
            'Lockstep: seconds before an unanswered observation is sent again.')).value
        if self.mode not in ('lockstep', 'realtime'):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        self.spec = get_spec(task)
        self.session = SimSession(task, seed, max_steps, end_on_success, auto_reset,
                                  sample_goals)
        self.frame = wire.WORLD_FRAME
        self.obs_pub = self.create_publisher(JointState, 'observation', wire.CONTROL_QOS)
        self.joint_pub = self.create_publisher(JointState, 'joint_states', wire.STATE_QOS)
        self.ee_pub = self.create_publisher(PoseStamped, 'ee_pose', wire.STATE_QOS)
        self.clock_pub = self.create_publisher(Clock, 'clock', wire.STATE_QOS)
        self.goal_pub = self.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        self.object_pub = self.image_pub = self.goal_image_pub = None
        if self.session.env.object_pose() is not None:
            self.object_pub = self.create_publisher(PoseStamped, 'object_pose',
                                                    wire.STATE_QOS)
        if self.spec.is_image:
            self.image_pub = self.create_publisher(Image, 'camera/image_raw', wire.STATE_QOS)
            self.goal_image_pub = self.create_publisher(Image, 'goal_image', wire.GOAL_QOS)
        self.end_pub = self.create_publisher(DiagnosticArray, 'episode_end', wire.EVENT_QOS)
        self.create_subscription(PoseStamped, 'goal', self.on_goal, wire.GOAL_QOS)
        self.create_subscription(JointState, 'action', self.on_action, wire.CONTROL_QOS)
        self.create_service(Trigger, 'reset', self.on_reset)
        self.pending_stamp: int | None = None
        self.held_action = np.zeros(self.spec.action_dim)
        self.last_sent = 0.0
        self.ignored_actions = 0
        self.report_bad_action = ProblemLog(self.get_logger().error)
        if self.mode == 'lockstep':
            self.create_timer(self.resend_period, self.resend_unanswered)
        else:
            self.create_timer(1.0 / (rate or 1.0 / self.spec.control_dt), self.realtime_step)
        self.after_reset()
        self.get_logger().info(f'task {task} in {self.mode} mode')

    # -- publishing -----------------------------------------------------------------------
    def publish_state(self) -> None:
        stamp = wire.time_from_seconds(self.session.sim_time)
        self.clock_pub.publish(Clock(clock=stamp))
        names, positions, velocities = self.session.env.joint_states()
        joints = JointState(name=names, position=positions.tolist(),
                            velocity=velocities.tolist())
        joints.header.stamp = stamp
        self.joint_pub.publish(joints)
        self.ee_pub.publish(wire.pose_message(self.session.env.ee_position(), stamp))
        if self.object_pub is not None:
            position, orientation = self.session.env.object_pose()
            self.object_pub.publish(wire.pose_message(position, stamp,
                                                      orientation=orientation))
        if self.image_pub is not None:
            # Before the observation: a policy pairs the two by stamp.
            self.image_pub.publish(wire.image_message(self.session.image(), stamp))
        if self.session.running:
            self.obs_pub.publish(wire.vector_message(self.session.state(),
                                                     self.spec.state_labels, stamp))
            self.pending_stamp = wire.stamp_key(stamp)
            self.last_sent = self.get_clock().now().nanoseconds * 1e-9
        else:
            self.pending_stamp = None

    def publish_terminal_observation(self, end) -> None:
        """Send s_T with the end's stamp; nothing waits for an answer to it (not pending)."""
        if end.final_state is not None:
            stamp = wire.time_from_seconds(end.time)
            if self.image_pub is not None and end.final_image is not None:
                self.image_pub.publish(wire.image_message(end.final_image, stamp))
            self.obs_pub.publish(wire.vector_message(
                end.final_state, self.spec.state_labels, stamp))

    def publish_episode_end(self, end) -> None:
        stamp = wire.time_from_seconds(end.time)
        self.end_pub.publish(wire.episode_end_message(
            stamp, end.episode, end.steps, end.success, end.reason, end.final_distance,
            self.get_namespace()))
        self.get_logger().info(f'episode {end.episode} ended: {end.reason} after {end.steps} '
                               f'steps, distance {end.final_distance:.3f} m')

    def publish_goal_image(self) -> None:
        if self.goal_image_pub is not None:
            stamp = wire.time_from_seconds(self.session.sim_time)
            self.goal_image_pub.publish(wire.image_message(self.session.goal_image(), stamp))

    def after_reset(self) -> None:
        if self.session.sample_goals:
            stamp = wire.time_from_seconds(self.session.sim_time)
            self.publish_goal_image()
            self.goal_pub.publish(wire.pose_message(self.session.goal_position, stamp))
        self.publish_state()

    # -- callbacks ------------------------------------------------------------------------
    def on_goal(self, msg: PoseStamped) -> None:
        try:
            position = wire.goal_position_from_pose(msg)
            if self.session.running and np.allclose(position, self.session.goal_position):
                return  # our own sampled goal coming back, or a repeat
            was_running = self.session.running
            self.session.set_goal(position)
        except ValueError as exc:
            self.get_logger().warning(f'goal rejected, keeping the previous one: {exc}')
            return
        self.publish_goal_image()
        if not was_running:
            self.publish_state()

    def on_action(self, msg: JointState) -> None:
        try:
            action = wire.vector_from_message(msg, self.spec.action_dim, 'action')
        except ValueError as exc:
            self.report_bad_action(f'action rejected: {exc}')
            return
        if self.mode == 'realtime':
            self.held_action = action
            return
        if wire.stamp_key(msg.header.stamp) != self.pending_stamp:
            self.ignored_actions += 1  # a duplicate answer, or one for an older observation
            return
        self.pending_stamp = None
        self.advance(action)

    def advance(self, action: np.ndarray) -> None:
        end = self.session.step(action)
        if end is not None:
            self.publish_terminal_observation(end)
            self.publish_episode_end(end)
            if self.session.auto_reset:
                self.after_reset()
                return
        self.publish_state()

    def realtime_step(self) -> None:
        if self.session.running:
            self.advance(self.held_action)
        else:
            self.publish_state()

    def resend_unanswered(self) -> None:
        now = self.get_clock().now().nanoseconds * 1e-9
        if self.pending_stamp is not None and now - self.last_sent >= self.resend_period:
            stamp = wire.time_from_seconds(self.session.sim_time)
            if self.image_pub is not None:
                self.image_pub.publish(wire.image_message(self.session.image(), stamp))
            self.obs_pub.publish(wire.vector_message(self.session.state(),
                                                     self.spec.state_labels, stamp))
            self.last_sent = now

    def on_reset(self, request, response):
        end = self.session.reset()
        if end is not None:
            self.publish_episode_end(end)
        self.held_action = np.zeros(self.spec.action_dim)
        self.after_reset()
        response.success = True
        response.message = ('reset; episode running with a sampled goal'
                            if self.session.running else 'reset; waiting for a goal')
        return response


def main(args=None):
    rclpy.init(args=args)
    try:
        node = SimBridgeNode()
    except (KeyError, ValueError, RenderingUnavailable) as exc:
        print(f'sim_bridge: {exc.args[0] if exc.args else exc}', file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
