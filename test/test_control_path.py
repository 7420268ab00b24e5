"""The control path's thread: it survives a failing callback, and it waits for configure."""
import time

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.lifecycle import TransitionCallbackReturn
from std_msgs.msg import String

from sim_bridge import wire
from sim_bridge.executor import ControlPath


def _spin_until(condition, nodes, seconds=10.0):
    executor = rclpy.executors.SingleThreadedExecutor()
    for node in nodes:
        executor.add_node(node)
    deadline = time.monotonic() + seconds
    while not condition() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
    for node in nodes:
        executor.remove_node(node)
    return condition()


def test_a_raising_callback_is_logged_and_the_thread_spins_on():
    rclpy.init()
    try:
        owner = rclpy.create_node('owner')
        sender = rclpy.create_node('sender')
        path = ControlPath(owner)
        got = []

        def callback(msg):
            if msg.data == 'bad':
                raise RuntimeError('a bug in a callback')
            got.append(msg.data)

        path.node.create_subscription(String, 'chatter', callback, wire.EVENT_QOS)
        pub = sender.create_publisher(String, 'chatter', wire.EVENT_QOS)
        assert _spin_until(lambda: pub.get_subscription_count() == 1, [sender])
        for data in ('one', 'bad', 'two', 'bad', 'three'):
            pub.publish(String(data=data))
        assert _spin_until(lambda: len(got) == 3, [sender]), got
        assert got == ['one', 'two', 'three']
        assert path.callback_errors == 2
        path.close()
        sender.destroy_node()
        owner.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_a_latched_goal_that_arrives_during_configure_waits_for_it(monkeypatch):
    # Under load the goal reached the control thread before configure had built the
    # forecast outlet; made certain here by a slow outlet.
    from dnce_ros.nodes import policy_node, reach_forecast
    real_init = reach_forecast.ReachForecastOutlet.__init__

    def slow_init(self, *args, **kwargs):
        time.sleep(0.5)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(reach_forecast.ReachForecastOutlet, '__init__', slow_init)
    rclpy.init(args=['--ros-args', '-p', 'task:=fetch_reach'])
    try:
        sender = rclpy.create_node('goal_sender')
        goal_pub = sender.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        goal = PoseStamped()
        goal.header.frame_id = wire.WORLD_FRAME
        goal.pose.position.x, goal.pose.position.y, goal.pose.position.z = 1.30, 0.80, 0.50
        goal.pose.orientation.w = 1.0
        goal_pub.publish(goal)  # latched: a reader that joins later still gets it
        node = policy_node.PolicyNode()
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert _spin_until(lambda: node.controller.has_goal, [sender, node])
        assert node.control.callback_errors == 0
        node.destroy_node()
        sender.destroy_node()
    finally:
        rclpy.try_shutdown()
