"""
policy_node: answers every observation with the DNCE actor's action for the current goal.

Subscribes ``goal`` (geometry_msgs/PoseStamped) and ``observation`` (sensor_msgs/JointState);
publishes ``action`` (sensor_msgs/JointState) stamped with the answered observation's stamp.
Image tasks also subscribe ``camera/image_raw`` and ``goal_image`` (sensor_msgs/Image, rgb8):
the actor sees the camera frame whose stamp equals the observation's, stacked with the goal
render; an observation is answered once both have arrived, in either order.

Actor updates: ``policy_update`` (std_msgs/String, latched) carries the path of a new
checkpoint; it is loaded in a background thread and swapped in between two observations, and
a file that cannot be loaded is refused with a warning (the current actor stays). A re-sent
observation (same stamp) gets the answer already given. With ``training`` the actor samples
(exploration) and answers are held while the learner publishes false on ``collect``
(std_msgs/Bool, latched: its update-to-data rate limit).
"""
from __future__ import annotations

import sys

import rclpy
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Bool, String

from sim_bridge import wire
from sim_bridge.problem_log import ProblemLog
from dnce_ros.control.policy import GoalReachingPolicy, StampPairer, default_checkpoint, load_actor
from dnce_ros.control.actor_updates import ActionOutlet, ActorUpdates
from sim_bridge.tasks import get_spec
from training.checkpoint import CheckpointError


class StartupError(Exception):
    """A configuration problem that must stop the node before it runs."""


class PolicyNode(Node):
    def __init__(self):
        super().__init__('policy_node')
        task = self.declare_parameter(
            'task', 'fetch_reach',
            ParameterDescriptor(description='Task name from sim_bridge.tasks.TASKS; fixes the '
                                'observation layout and the goal space.', read_only=True)).value
        path = self.declare_parameter(
            'checkpoint', '',
            ParameterDescriptor(description='Path to a safetensors checkpoint written by '
                                '`dnce train`; empty = the checkpoint shipped for the task.',
                                read_only=True)).value
        device = self.declare_parameter(
            'device', 'cpu',
            ParameterDescriptor(description="Inference device: 'cpu' (numpy, lowest latency), "
                                "'cuda' or 'auto'.", read_only=True)).value
        deterministic = self.declare_parameter(
            'deterministic', True,
            ParameterDescriptor(description='Act with the policy mode (true) or sample from '
                                'the stochastic actor (false, for exploration).')).value
        self.training = self.declare_parameter(
            'training', False,
            ParameterDescriptor(description='Training with a learner: sample from the '
                                'stochastic actor (overrides deterministic) and pause while '
                                'the learner publishes false on collect.', read_only=True)).value
        seed = self.declare_parameter(
            'seed', 0, ParameterDescriptor(description='Seed of the exploration noise.',
                                           read_only=True)).value
        try:
            spec = get_spec(task)
        except KeyError as exc:
            raise StartupError(exc.args[0]) from None
        path = path or str(default_checkpoint(task))
        try:
            actor = load_actor(path, spec, device)
        except CheckpointError as exc:
            raise StartupError(str(exc)) from None
        self.spec = spec
        self.policy = GoalReachingPolicy(spec, actor, deterministic and not self.training, seed)
        self.action_pub = ActionOutlet(
            self.create_publisher(JointState, 'action', wire.CONTROL_QOS), self.training)
        self.updates = ActorUpdates(lambda p: load_actor(p, spec, device),
                                    self.get_logger().info, self.get_logger().warning)
        self.create_subscription(String, 'policy_update', lambda m: self.updates.request(m.data),
                                 wire.UPDATE_QOS)
        if self.training:
            self.create_subscription(Bool, 'collect', lambda m: self.action_pub.set_open(m.data),
                                     wire.UPDATE_QOS)
        self.create_subscription(PoseStamped, 'goal', self.on_goal, wire.GOAL_QOS)
        self.pairer = None
        if spec.is_image:
            self.pairer = StampPairer()
            self.create_subscription(Image, 'goal_image', self.on_goal_image, wire.GOAL_QOS)
            self.create_subscription(Image, 'camera/image_raw', self.on_image,
                                     wire.STATE_QOS)
        self.create_subscription(JointState, 'observation', self.on_observation,
                                 wire.CONTROL_QOS)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.report_bad_observation = ProblemLog(self.get_logger().error)
        self.get_logger().info(f'task {task}, checkpoint {path}, device {device}; waiting for '
                               f'a goal on {self.resolve_topic_name("goal")}')

    def _on_set_parameters(self, params):
        for p in params:
            if p.name == 'deterministic':
                self.policy.deterministic = bool(p.value) and not self.training
        return SetParametersResult(successful=True)

    def on_goal(self, msg: PoseStamped) -> None:
        try:
            position = wire.goal_position_from_pose(msg)
            self.policy.set_goal_position(position)
        except ValueError as exc:
            self.get_logger().warning(f'goal rejected, keeping the previous one: {exc}')
            return
        self.get_logger().info(f'new goal {position.round(3).tolist()}')

    def on_goal_image(self, msg: Image) -> None:
        try:
            self.policy.set_goal_image(wire.image_from_message(msg, self.spec.image_shape))
        except ValueError as exc:
            self.get_logger().warning(f'goal image rejected, keeping the previous one: {exc}')

    def on_image(self, msg: Image) -> None:
        try:
            image = wire.image_from_message(msg, self.spec.image_shape)
        except ValueError as exc:
            self.report_bad_observation(f'camera image rejected: {exc}')
            return
        if self.pairer.add_image(wire.stamp_key(msg.header.stamp), image):
            self.answer(image, msg.header.stamp)  # its observation came first

    def on_observation(self, msg: JointState) -> None:
        self.updates.swap(self.policy)  # between two steps, never during one
        if self.pairer is not None:
            self.on_image_observation(msg)
            return
        try:
            state = wire.vector_from_message(msg, self.spec.state_dim, 'observation')
        except ValueError as exc:
            self.report_bad_observation(f'observation rejected: {exc}')
            return
        if self.policy.goal is None:
            self.get_logger().info('observation received but no goal yet',
                                   throttle_duration_sec=5.0)
            return
        action = self.policy.act(state)
        self.action_pub.publish(
            wire.vector_message(action, self.spec.action_labels, msg.header.stamp))

    def on_image_observation(self, msg: JointState) -> None:
        # The vector is checked, but the actor acts on the camera frame of the same stamp.
        try:
            wire.vector_from_message(msg, len(self.spec.state_labels), 'observation')
        except ValueError as exc:
            self.report_bad_observation(f'observation rejected: {exc}')
            return
        image = self.pairer.add_observation(wire.stamp_key(msg.header.stamp))
        if image is not None:
            self.answer(image, msg.header.stamp)

    def answer(self, image, stamp) -> None:
        if self.policy.goal is None:
            self.get_logger().info('observation received but no goal image yet',
                                   throttle_duration_sec=5.0)
            return
        action = self.policy.act(image)
        self.action_pub.publish(wire.vector_message(action, self.spec.action_labels, stamp))


def main(args=None):
    rclpy.init(args=args)
    try:
        node = PolicyNode()
    except StartupError as exc:
        print(f'policy_node: {exc}', file=sys.stderr)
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
