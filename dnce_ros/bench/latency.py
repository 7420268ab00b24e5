"""
``dnce bench latency``: observation -> action round trip through policy_node vs an echo node.

Both nodes run as separate processes at the same time, in their own namespaces; this process
publishes observations to each in turn and times the reply with the matching stamp.
"""
from __future__ import annotations

import os
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from sim_bridge import wire
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
from sim_bridge.tasks import get_spec


class RoundTripClient(Node):
    def __init__(self, targets: list[str]):
        super().__init__('latency_bench')
        self.obs_pubs = {t: self.create_publisher(JointState, f'{t}/observation',
                                                  wire.CONTROL_QOS) for t in targets}
        self.goal_pubs = {t: self.create_publisher(PoseStamped, f'{t}/goal', wire.GOAL_QOS)
                          for t in targets}
        self.replies: dict[int, int] = {}
        for t in targets:
            self.create_subscription(JointState, f'{t}/action', self.on_action,
                                     wire.CONTROL_QOS)

    def on_action(self, msg):
        self.replies[wire.stamp_key(msg.header.stamp)] = time.perf_counter_ns()


def run_latency_bench(task: str = 'fetch_reach', rounds: int = 2000, warmup: int = 200,
                      checkpoint: str = '', log_dir=None) -> dict:
    spec = get_spec(task)
    env = ros_environment()
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    targets = ['/bench_policy', '/bench_echo']
    rtt = {t: [] for t in targets}
    with ProcessGroup() as group:
        group.start('policy_node', {'task': task, 'checkpoint': checkpoint},
                    namespace='/bench_policy', env=env, log_dir=log_dir)
        group.start('echo_node', namespace='/bench_echo', env=env, log_dir=log_dir)
        rclpy.init()
        client = RoundTripClient(targets)
        spin = lambda s: rclpy.spin_once(client, timeout_sec=s)  # noqa: E731
        try:
            goal = (np.array(spec.goal_low) + np.array(spec.goal_high)) / 2
            for t in targets:
                client.goal_pubs[t].publish(
                    wire.pose_message(goal, wire.time_from_seconds(0)))
            wait_until(lambda: all(client.count_subscribers(f'{t}/observation') >= 1
                                   and client.count_publishers(f'{t}/action') >= 1
                                   for t in targets), 60.0, spin, group, 'the nodes to start')
            rng = np.random.default_rng(0)
            state = rng.normal(size=spec.state_dim)
            stamp_ns = 1_000_000_000
            for i in range(warmup + rounds):
                for t in targets:
                    stamp_ns += 1000
                    stamp = wire.time_from_seconds(stamp_ns * 1e-9)
                    key = wire.stamp_key(stamp)
                    msg = wire.vector_message(state, spec.state_labels, stamp)
                    start = time.perf_counter_ns()
                    client.obs_pubs[t].publish(msg)
                    wait_until(lambda: key in client.replies, 10.0, spin, group,
                               f'a reply from {t}')
                    if i >= warmup:
                        rtt[t].append(client.replies.pop(key) - start)
                    else:
                        client.replies.pop(key)
        finally:
            client.destroy_node()
            rclpy.try_shutdown()
    policy_us = np.array(rtt['/bench_policy']) / 1e3
    echo_us = np.array(rtt['/bench_echo']) / 1e3
    figures = {
        'ratio_p50': float(np.percentile(policy_us, 50) / np.percentile(echo_us, 50)),
        'ratio_p99': float(np.percentile(policy_us, 99) / np.percentile(echo_us, 99)),
        'policy_p50_us': float(np.percentile(policy_us, 50)),
        'policy_p99_us': float(np.percentile(policy_us, 99)),
        'echo_p50_us': float(np.percentile(echo_us, 50)),
        'echo_p99_us': float(np.percentile(echo_us, 99)),
        'rounds': rounds, 'task': task,
    }
    return figures


def print_table(f: dict) -> None:
    print(f'observation -> action round trip, {f["rounds"]} rounds each, interleaved')
    print(f'{"node":<14}{"p50 [us]":>10}{"p99 [us]":>10}')
    print(f'{"policy_node":<14}{f["policy_p50_us"]:>10.0f}{f["policy_p99_us"]:>10.0f}')
    print(f'{"echo_node":<14}{f["echo_p50_us"]:>10.0f}{f["echo_p99_us"]:>10.0f}')
    print(f'{"ratio":<14}{f["ratio_p50"]:>10.2f}{f["ratio_p99"]:>10.2f}')
