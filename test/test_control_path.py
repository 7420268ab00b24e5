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


def test_goals_wait_unspun_and_are_taken_in_one_call_in_arrival_order_each_once():
    """policy_node's goal readers: nothing runs per goal until the control path takes them."""
    from sim_bridge.executor import hidden_node
    rclpy.init()
    try:
        owner = rclpy.create_node('owner')
        sender = rclpy.create_node('sender')
        intake = hidden_node(owner, 'goals')  # added to no executor
        got = []
        sub = wire.AnyQosSubscription(intake, PoseStamped, 'goal', got.append)
        latched = sender.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        volatile = sender.create_publisher(PoseStamped, 'goal', 10)  # reaches one reader
        deadline = time.monotonic() + 10.0
        while (latched.get_subscription_count() < 2 or volatile.get_subscription_count() < 1) \
                and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sub.take_pending() == 0 and got == []
        for i, pub in enumerate([latched, volatile, latched, volatile]):
            pub.publish(wire.pose_message((1.0, 0.5, i * 0.01), wire.time_from_seconds(i)))
        time.sleep(0.5)  # no callback runs meanwhile: no executor spins the intake node
        assert got == []
        # Five samples: the best-effort reader has all four, the latched one (depth 1) the
        # newest latched goal, its twin. Four goals, in the order sent, each once.
        assert sub.take_pending() == 5
        assert [m.header.stamp.sec for m in got] == [0, 1, 2, 3]
        assert sub.duplicates == 1 and sub.take_pending() == 0
        # A burst larger than one call's limit is left for the next call, not dropped.
        for i in range(5):
            volatile.publish(wire.pose_message((1.0, 0.5, 0.0), wire.time_from_seconds(10 + i)))
        time.sleep(0.5)
        assert sub.take_pending(limit=3) == 3 and sub.take_pending(limit=3) == 2
        assert [m.header.stamp.sec for m in got[4:]] == [10, 11, 12, 13, 14]
        sub.destroy(intake)
        for node in (intake, sender, owner):
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_a_ready_taker_takes_goals_as_they_come_but_only_while_it_holds_the_lock():
    import threading

    from sim_bridge.executor import ReadyTaker, hidden_node
    rclpy.init()
    try:
        owner = rclpy.create_node('owner')
        sender = rclpy.create_node('sender')
        intake = hidden_node(owner, 'goals')
        got, lock = [], threading.Lock()
        sub = wire.AnyQosSubscription(intake, PoseStamped, 'goal', got.append)
        taker = ReadyTaker(owner.context, sub.subscriptions, sub.take_pending, lock, 'goals')
        pub = sender.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        with lock:  # as policy_node's control path while it answers an observation
            pub.publish(wire.pose_message((1.0, 0.5, 0.4), wire.time_from_seconds(7)))
            time.sleep(0.5)
            assert got == []
            assert sub.take_pending() == 2 and len(got) == 1  # the holder takes it first
        pub.publish(wire.pose_message((1.0, 0.5, 0.5), wire.time_from_seconds(8)))
        deadline = time.monotonic() + 10.0
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [m.header.stamp.sec for m in got] == [7, 8] and sub.duplicates == 2
        taker.close()
        assert not taker._thread.is_alive()
        sub.destroy(intake)
        for node in (intake, sender, owner):
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
