"""echo_node: republishes every observation as an action, unchanged: the latency baseline."""
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState

from sim_bridge import wire


class EchoNode(Node):
    def __init__(self):
        super().__init__('echo_node')
        self.pub = self.create_publisher(JointState, 'action', wire.CONTROL_QOS)
        self.create_subscription(JointState, 'observation', self.pub.publish,
                                 wire.CONTROL_QOS)


def main(args=None):
    rclpy.init(args=args)
    node = EchoNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
