"""
echo_node: the latency baselines of ``dnce bench latency``.

Default: republishes every ``observation`` as an ``action``, unchanged (the wire format and
QoS policy_node uses, without the actor). With ``bare:=true`` it is the bare rclpy
ping-pong instead: a std_msgs/Float64MultiArray on ``ping`` comes back on ``pong`` with the
default QoS, spun by a SingleThreadedExecutor, which is the transport's own cost.
"""
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sim_bridge import wire


class EchoNode(Node):
    def __init__(self):
        super().__init__('echo_node')
        if self.declare_parameter('bare', False).value:
            pong = self.create_publisher(Float64MultiArray, 'pong', 10)
            self.create_subscription(Float64MultiArray, 'ping', pong.publish, 10)
            return
        self.pub = self.create_publisher(JointState, 'action', wire.CONTROL_QOS)
        self.create_subscription(JointState, 'observation', self.pub.publish,
                                 wire.CONTROL_QOS)


def main(args=None):
    rclpy.init(args=args)
    node = EchoNode()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
