"""policy_node's reach forecast over real DDS: stamps, wire format, marker, refusal."""
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker

from dnce_ros.control.forecast import forecast_from_fields
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until
from sim_bridge import wire
from sim_bridge.tasks import get_spec

pytestmark = pytest.mark.dds
SPEC = get_spec('fetch_reach')


class Watcher(Node):
    def __init__(self):
        super().__init__('forecast_watcher')
        self.forecasts, self.markers, self.observations, self.ends = [], [], [], []
        self.status: dict = {}
        sub = self.create_subscription
        sub(JointState, 'reach_forecast', self.forecasts.append, wire.STATE_QOS)
        sub(Marker, 'goal_marker', self.markers.append, wire.MARKER_QOS)
        sub(JointState, 'observation', lambda m: self.observations.append(
            wire.stamp_key(m.header.stamp)), wire.CONTROL_QOS)
        sub(DiagnosticArray, 'episode_end', self.ends.append, wire.EVENT_QOS)
        sub(DiagnosticArray, '/diagnostics', self.on_diagnostics, wire.DIAGNOSTICS_QOS)
        self.goal_pub = self.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)

    def on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.endswith(': policy'):
                self.status = {kv.key: kv.value for kv in status.values}

    def spin(self, seconds):
        rclpy.spin_once(self, timeout_sec=seconds)

    def send_goal(self, position, group):
        wait_until(lambda: self.goal_pub.get_subscription_count() >= 2, 60.0, self.spin, group,
                   'the goal subscriptions of sim_bridge and policy_node')
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            self.spin(0.02)
        self.goal_pub.publish(wire.pose_message(position, self.get_clock().now().to_msg()))


def test_forecasts_are_stamped_by_their_observation_and_unlikely_goals_refused(tmp_path):
    env = ros_environment()
    rclpy.init()
    try:
        with ProcessGroup() as group:
            group.start('sim_bridge', {'task': 'fetch_reach', 'seed': 5}, env=env,
                        log_dir=tmp_path)
            policy = group.start('policy_node', {'task': 'fetch_reach'}, env=env,
                                 log_dir=tmp_path)
            w = Watcher()
            first = (1.30, 0.80, 0.50)
            w.send_goal(first, group)
            wait_until(lambda: w.ends, 60.0, w.spin, group, 'the first episode to end')
            wait_until(lambda: any(m.id == 1 and 'ETA' in m.text for m in w.markers), 10.0,
                       w.spin, group, 'a labelled goal marker')
            assert w.forecasts, 'no reach_forecast'
            # Reliable delivery is eventual: a sample lost on the way is sent again after the
            # writer's next heartbeat (Fast DDS: 3 s), so the observations behind the
            # forecasts may come after them.
            # On a loaded machine the watcher's reader can match sim_bridge's writer after
            # its first observation went out: forecasts from before that are not checked.

            def answered():
                return [wire.stamp_key(m.header.stamp) for m in w.forecasts
                        if wire.stamp_key(m.header.stamp) >= min(w.observations, default=0)]
            wait_until(lambda: w.observations and set(answered()) <= set(w.observations), 10.0,
                       w.spin, group, 'the observations the forecasts answer')
            stamps = set(w.observations)
            seen = [m for m in w.forecasts if wire.stamp_key(m.header.stamp) >= min(stamps)]
            assert len(seen) >= len(w.forecasts) - 2, (len(seen), len(w.forecasts))
            for msg in seen:
                assert wire.stamp_key(msg.header.stamp) in stamps
                assert np.all(np.isfinite(msg.position))
                f = forecast_from_fields(list(msg.name), list(msg.position), SPEC.control_dt)
                assert f.distribution.sum() == pytest.approx(1.0, abs=1e-6)
                assert 1 <= f.p50_steps <= f.p90_steps <= f.bins
                assert f.probability is not None and 0.0 <= f.probability <= 1.0
                assert f.eta_steps is not None and f.eta_steps >= 0.0  # the shipped map has one
                assert f.goal_position == pytest.approx(first)
            sphere = [m for m in w.markers if m.id == 0][-1]
            assert sphere.type == Marker.SPHERE and sphere.header.frame_id == 'world'
            assert (sphere.pose.position.x, sphere.pose.position.y) == first[:2]
            # Refusal: every goal is now below the bar; the next one is refused.
            params = AsyncParameterClient(w, 'policy_node')
            wait_until(params.services_are_ready, 30.0, w.spin, group, 'parameter services')
            future = params.set_parameters([Parameter('reject_unreachable', value=True),
                                            Parameter('min_reach_probability', value=1.0)])
            wait_until(future.done, 10.0, w.spin, group, 'set_parameters')
            assert all(r.successful for r in future.result().results)
            w.send_goal((1.25, 0.65, 0.45), group)
            wait_until(lambda: w.status.get('goals_refused_unreachable') == '1', 20.0, w.spin,
                       group, 'the refusal in /diagnostics')
            sphere = [m for m in w.markers if m.id == 0][-1]
            assert (sphere.pose.position.x, sphere.pose.position.y) == first[:2]
            w.destroy_node()
            policy.stop()
        log = (tmp_path / 'policy_node.log').read_text()
        assert 'goal refused, keeping the previous one' in log and 'P(reach)' in log
    finally:
        rclpy.try_shutdown()
