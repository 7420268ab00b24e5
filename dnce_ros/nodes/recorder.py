"""
The bag recorder: writes the topics the learner needs to a rosbag2 directory.

Subscribes, for each robot namespace, ``observation``, ``action``, ``episode_end`` and ``goal``
as serialized messages and writes them unchanged (CDR, log time = receive time) with the
``rosbags`` library: rosbag2 version 9, mcap (default) or sqlite3. Every ``flush_period``
seconds the pending data is made durable, so a recorder that is killed loses at most that
much; a clean stop (SIGINT) writes metadata.yaml. ``ros2 bag record`` of the same topics
makes an equivalent bag.
"""
from __future__ import annotations

import signal
import sys
import time

import rclpy
import rclpy.executors
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState

from sim_bridge import wire
from sim_bridge.executor import init_for_clean_stop
from dnce_ros.data.bag_topics import learner_topics, robot_namespaces
from dnce_ros.data.bag_writer import BagWriter

MSG_CLASSES = {'observation': JointState, 'action': JointState, 'goal': PoseStamped,
               'episode_end': DiagnosticArray}


class RecorderNode(Node):
    def __init__(self, out: str = '', storage: str = '', robots: int | None = None):
        super().__init__('bag_recorder')
        p = self.declare_parameter
        out = out or p('out', 'runs/bag', ParameterDescriptor(
            description='The bag directory to create (must not exist).', read_only=True)).value
        storage = storage or p('storage', 'mcap', ParameterDescriptor(
            description="'mcap' or 'sqlite3'.", read_only=True)).value
        count = p('robots', 0, ParameterDescriptor(
            description='0: this namespace; N: namespaces <robot_prefix>0..N-1.',
            read_only=True)).value if robots is None else robots
        prefix = p('robot_prefix', 'robot_', ParameterDescriptor(read_only=True)).value
        period = p('flush_period', 1.0, ParameterDescriptor(
            description='Seconds between flushes to disk.', read_only=True)).value
        base = self.get_namespace().rstrip('/')
        namespaces = [base + ns if ns else base for ns in robot_namespaces(count, prefix)]
        topics = learner_topics(namespaces)
        self.writer = BagWriter(out, [(t, msgtype, wire.LEARNER_TOPICS[kind][1])
                                      for t, kind, msgtype in topics], storage)
        for topic, kind, _ in topics:
            def write(data, topic=topic):
                self.writer.write(topic, time.time_ns(), data)
            if kind == 'goal':  # from publishers of any QoS, with the latched history
                wire.AnyQosSubscription(self, PoseStamped, topic, write,
                                        depth=wire.GOAL_RECORD_QOS.depth, raw=True)
                continue
            self.create_subscription(MSG_CLASSES[kind], topic, write, wire.INGEST_QOS,
                                     raw=True)
        self.create_timer(period, self.writer.flush)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, wire.DIAGNOSTICS_TOPIC,
                                                     wire.DIAGNOSTICS_QOS)
        self.create_timer(1.0, self.publish_diagnostics)
        self.get_logger().info(f'recording {len(topics)} topics to {out} ({storage})')

    def publish_diagnostics(self) -> None:
        counts = dict(self.writer.counts)
        status = wire.diagnostic_status(
            f'{self.get_name()}: recorder', DiagnosticStatus.OK,
            f'{sum(counts.values())} messages written', counts, self.get_namespace())
        self.diagnostics_pub.publish(wire.diagnostics_message(
            [status], self.get_clock().now().to_msg()))

    def drain(self, quiet_s: float = 0.3, limit_s: float = 10.0) -> None:
        """
        Write what the readers still hold, until nothing arrives for ``quiet_s``.

        On a loaded machine the recorder runs behind its publishers: at a stop, thousands of
        samples can wait in its readers (INGEST_QOS keeps 10 000), and closing at once would
        drop them silently (measured: 30 episodes recorded as 0 to 16).
        """
        executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        executor.add_node(self)
        deadline, quiet_since = time.monotonic() + limit_s, time.monotonic()
        try:
            while time.monotonic() < deadline and time.monotonic() - quiet_since < quiet_s:
                before = sum(self.writer.counts.values())
                executor.spin_once(timeout_sec=0.05)
                if sum(self.writer.counts.values()) != before:
                    quiet_since = time.monotonic()
        finally:
            executor.remove_node(self)

    def close(self) -> dict:
        self.writer.close()
        return dict(self.writer.counts)


def main(args=None):
    wire.bound_message_memory()  # before the middleware starts
    # SIGINT / SIGTERM interrupt the spin but leave the middleware up, so what the readers
    # still hold is written before the bag is closed.
    init_for_clean_stop(args)
    try:
        node = RecorderNode()
    except (ValueError, OSError) as exc:
        rclpy.logging.get_logger('bag_recorder').fatal(str(exc))
        print(f'bag_recorder: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    except Exception as exc:  # rosbags WriterError: the bag exists
        rclpy.logging.get_logger('bag_recorder').fatal(str(exc))
        print(f'bag_recorder: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the bag
        try:
            if rclpy.ok(context=node.context):
                node.drain()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        counts = node.close()
        print(f'bag_recorder: wrote {sum(counts.values())} messages', file=sys.stderr)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
