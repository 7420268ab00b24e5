"""
What a ROS 2 engineer does in the first hour, over real DDS between processes (issue 13).

Goals from publishers of every QoS, sim time and namespaced clocks, the lifecycle services,
parameters through rclpy's parameter client (what `ros2 param` calls), /diagnostics, command
safety (stop, action_timeout, clamped cmd_twist), goal outcomes and the cancel service, and a
policy that builds its observation from the standard topics alone.
"""
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import DescribeParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import Trigger

from sim_bridge import wire
from sim_bridge.tasks import get_spec
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until

pytestmark = pytest.mark.dds
SPEC = get_spec('fetch_reach')
# The README's `ros2 topic pub --once /goal ...` goal.
README_GOAL = (1.40, 0.80, 0.50)


@pytest.fixture(autouse=True)
def default_context():
    rclpy.init()
    yield
    rclpy.try_shutdown()


def qos(reliable: bool, latched: bool) -> QoSProfile:
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


class Operator(Node):
    """A user's node in the robot's namespace: goals, resets, and everything the nodes say."""

    def __init__(self, namespace: str = ''):
        super().__init__('operator', namespace=namespace)
        self.ends, self.outcomes, self.actions, self.twists, self.grippers = [], [], [], [], []
        self.observations, self.clock, self.ee = [], [], []
        self.diagnostics: dict[str, list] = {}
        sub = self.create_subscription
        sub(DiagnosticArray, 'episode_end', lambda m: self.ends.append(
            wire.parse_episode_end(m)), wire.EVENT_QOS)
        sub(DiagnosticArray, 'goal_outcome', lambda m: self.outcomes.append(
            wire.parse_goal_outcome(m)), wire.EVENT_QOS)
        sub(JointState, 'action', self.actions.append, wire.CONTROL_QOS)
        sub(JointState, 'observation', self.observations.append, wire.CONTROL_QOS)
        sub(TwistStamped, 'cmd_twist', self.twists.append, wire.CONTROL_QOS)
        sub(Float64, 'gripper_command', self.grippers.append, wire.CONTROL_QOS)
        sub(PoseStamped, 'ee_pose', self.ee.append, wire.STATE_QOS)
        sub(Clock, 'clock', lambda m: self.clock.append(wire.stamp_key(m.clock)),
            wire.STATE_QOS)
        sub(DiagnosticArray, '/diagnostics', self.on_diagnostics, wire.DIAGNOSTICS_QOS)
        self.reset_client = self.create_client(Trigger, 'reset')
        self.stop_pub = self.create_publisher(Bool, 'stop', wire.GOAL_QOS)
        self.goal_pubs = {}

    def on_diagnostics(self, msg):
        for status in msg.status:
            self.diagnostics.setdefault(status.name, []).append(
                (status.level, status.message, {kv.key: kv.value for kv in status.values}))

    def spin(self, seconds):
        rclpy.spin_once(self, timeout_sec=seconds)

    def settle(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.spin(0.02)

    def call(self, client, request, group, what):
        wait_until(client.service_is_ready, 60.0, self.spin, group, what)
        future = client.call_async(request)
        wait_until(future.done, 20.0, self.spin, group, what)
        return future.result()

    def publish_goal(self, position, profile: QoSProfile, frame='world', group=None):
        key = (profile.reliability, profile.durability)
        if key not in self.goal_pubs:
            self.goal_pubs[key] = self.create_publisher(PoseStamped, 'goal', profile)
        pub = self.goal_pubs[key]
        # As `ros2 topic pub --once` does: wait until a subscription matched, then publish.
        wait_until(lambda: pub.get_subscription_count() >= 2, 60.0, self.spin, group,
                   'the goal subscriptions of sim_bridge and policy_node')
        self.settle(0.2)  # the other side matches too (`ros2 topic pub` keeps alive as long)
        pub.publish(wire.pose_message(position, self.get_clock().now().to_msg(), frame=frame))

    def wait_end(self, seen, group, timeout=60.0):
        wait_until(lambda: any(e['reason'] != 'reset' for e in self.ends[seen:]), timeout,
                   self.spin, group, 'the episode to end')
        return next(e for e in self.ends[seen:] if e['reason'] != 'reset')


def test_goals_from_every_qos_reach_with_sim_time_and_late_joiners(tmp_path):
    env = ros_environment()
    with ProcessGroup() as group:
        op = Operator()
        # A latched goal published before any node runs: both must still get it.
        latched = op.create_publisher(PoseStamped, 'goal', qos(True, True))
        latched.publish(wire.pose_message(README_GOAL, wire.time_from_seconds(0)))
        params = {'task': 'fetch_reach', 'use_sim_time': True}
        group.start('sim_bridge', {**params, 'seed': 4}, env=env, log_dir=tmp_path)
        policy = group.start('policy_node', params, env=env, log_dir=tmp_path)
        end = op.wait_end(0, group, timeout=120.0)
        assert end['success'], end
        base, offset = wire.base_frame('fetch_reach')
        cases = [(True, False, 'world'), (False, False, 'world'), (False, True, 'world'),
                 (True, True, base)]
        goals = np.random.default_rng(3).uniform(SPEC.goal_low, SPEC.goal_high, (4, 3))
        for (reliable, durable, frame), goal in zip(cases, goals):
            op.call(op.reset_client, Trigger.Request(), group, 'reset')
            seen = len(op.ends)
            sent = goal - np.asarray(offset) if frame == base else goal
            op.publish_goal(sent, qos(reliable, durable), frame, group)
            end = op.wait_end(seen, group)
            assert end['success'] and end['final_distance'] < 0.05, (reliable, durable, end)
        op.settle(1.2)
        assert op.clock, 'nothing on the absolute /clock'
        sim_diag = op.diagnostics['sim_bridge: simulation'][-1]
        policy_diag = op.diagnostics['policy_node: policy'][-1]
        op.destroy_node()
    # Each goal exactly once (5 goals, duplicates from the two readers dropped).
    assert policy_diag[2]['goals'] == '5', policy_diag
    assert int(sim_diag[2]['duplicate_goals_dropped']) >= 1, sim_diag
    assert policy_diag[2]['goals_reached'] == '5', policy_diag
    assert sim_diag[0] == b'\x00' and policy_diag[0] == b'\x00', (sim_diag, policy_diag)
    for key in ('steps_per_s', 'episodes_success', 'rejected_actions', 'waiting_for_action_s'):
        assert key in sim_diag[2]
    for key in ('observations_per_s', 'action_latency_p50_us', 'checkpoint', 'goals_replaced'):
        assert key in policy_diag[2]
    assert 'goal rejected' not in policy.log_tail(400)


def test_realtime_namespaced_sim_time_reaches_and_stops_on_a_dead_policy(tmp_path):
    env = ros_environment()
    ns = '/robot_7'
    with ProcessGroup() as group:
        params = {'task': 'fetch_reach', 'use_sim_time': True}
        sim = group.start('sim_bridge', {**params, 'mode': 'realtime', 'rate': 50.0,
                                         'action_timeout': 0.3, 'max_episode_steps': 100000},
                          namespace=ns, env=env, log_dir=tmp_path)
        policy = group.start('policy_node', params, namespace=ns, env=env, log_dir=tmp_path)
        op = Operator(ns)
        root = Operator()  # the absolute /clock must stay silent: each robot has its own
        # Latched: under a loaded CPU a node can match the publisher after the goal was sent
        # (seen in CI: neither node logged the goal), and a volatile goal is then lost; the
        # QoS variants themselves are the subject of the test above.
        op.publish_goal(README_GOAL, qos(True, True), group=group)
        # Realtime: the sim steps on the wall clock whether or not an answer came in time, so
        # under a loaded CPU the reach takes longer than in lockstep.
        end = op.wait_end(0, group, timeout=180.0)
        assert end['success'], end
        assert op.clock and not root.clock
        root.destroy_node()
        # The policy dies: after action_timeout the sim applies zero motion, once warned.
        policy.stop()
        group.children.remove(policy)
        op.call(op.reset_client, Trigger.Request(), group, 'reset')
        latched = op.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        latched.publish(wire.pose_message(np.array(SPEC.goal_low) + 0.01,
                                          wire.time_from_seconds(0)))
        act = op.create_publisher(JointState, 'action', wire.CONTROL_QOS)
        wait_until(lambda: act.get_subscription_count() >= 1, 30.0, op.spin, group, 'sim')
        wait_until(lambda: op.observations, 30.0, op.spin, group, 'an observation')

        def drive(dx):  # answers to the latest observation: the sim steps on them
            act.publish(wire.vector_message([dx, 0.0, 0.0, 0.0], SPEC.action_labels,
                                            op.observations[-1].header.stamp))
        for _ in range(5):
            drive(0.3)  # held, 0.3 would move the gripper 7.5 mm a step (0.19 m in 0.5 s)
            op.settle(0.02)
        op.settle(1.0)
        before = len(op.ee)
        op.settle(0.5)
        still = [np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
                 for m in op.ee[before:]]
        assert len(still) > 5
        assert np.ptp(np.array(still), axis=0).max() < 0.01, 'the arm kept moving'
        # A fresh action moves it again.
        x0 = still[-1][0]
        for _ in range(10):
            drive(-1.0)
            op.settle(0.03)
        assert sim.alive()
        assert op.ee[-1].pose.position.x < x0 - 0.01, (len(op.ee), op.ee[-1].header.stamp)
        op.destroy_node()
    log = sim.log_tail(300)
    assert log.count('(action_timeout): applying zero motion') == 1, log
    assert 'fresh action: motion resumes' in log


def test_lifecycle_and_parameters_from_rclpy(tmp_path):
    env = ros_environment()
    with ProcessGroup() as group:
        policy = group.start('policy_node', {'autostart': False,
                                             'checkpoint': str(tmp_path / 'missing.safetensors')},
                             env=env, log_dir=tmp_path)
        op = Operator()
        get_state = op.create_client(GetState, '/policy_node/get_state')
        change = op.create_client(ChangeState, '/policy_node/change_state')

        def state():
            return op.call(get_state, GetState.Request(), group, 'get_state').current_state.label

        def transition(tid):
            return op.call(change, ChangeState.Request(transition=Transition(id=tid)), group,
                           'change_state').success
        assert state() == 'unconfigured'
        assert not transition(Transition.TRANSITION_CONFIGURE)  # the checkpoint is missing
        assert state() == 'unconfigured'
        wait_until(lambda: any(d[0] == b'\x02' and 'missing.safetensors does not exist' in d[1]
                               for d in op.diagnostics.get('policy_node: policy', [])),
                   10.0, op.spin, group, 'the ERROR on /diagnostics')

        params = AsyncParameterClient(op, 'policy_node')
        wait_until(lambda: params.services_are_ready(), 30.0, op.spin, group, 'param services')

        def set_(*items):
            future = params.set_parameters([Parameter(k, value=v) for k, v in items])
            wait_until(future.done, 10.0, op.spin, group, 'set_parameters')
            return future.result().results
        ok = set_(('checkpoint', ''))  # the shipped one
        assert ok[0].successful
        assert transition(Transition.TRANSITION_CONFIGURE) and state() == 'inactive'

        # Ranges, read-only, and the two-corner workspace check, as `ros2 param set` sees them.
        results = set_(('max_speed', 20.0), ('task', 'fetch_push'),
                       ('workspace_min', [1.0, 0.5]), ('max_speed', 0.2),
                       ('deterministic', False), ('goal_timeout_steps', -1))
        assert [r.successful for r in results] == [False, False, False, True, True, False]
        assert 'workspace_min and workspace_max need 3 values' in results[2].reason
        describe = op.create_client(DescribeParameters, '/policy_node/describe_parameters')
        d = op.call(describe, DescribeParameters.Request(names=['max_speed', 'seed']), group,
                    'describe').descriptors
        assert d[0].floating_point_range[0].to_value == 10.0
        assert d[1].integer_range[0].from_value == 0

        # Inactive: observations are not answered; active: they are; deactivated: not again.
        goal_pub = op.create_publisher(PoseStamped, 'goal', wire.GOAL_QOS)
        obs_pub = op.create_publisher(JointState, 'observation', wire.CONTROL_QOS)
        goal_pub.publish(wire.pose_message(README_GOAL, wire.time_from_seconds(0)))
        wait_until(lambda: obs_pub.get_subscription_count() >= 1, 20.0, op.spin, group, 'sub')
        state_vec = np.r_[np.array(README_GOAL) - 0.1, np.zeros(7)]

        def answered(seconds, tries=5):
            stamp = wire.time_from_seconds(seconds)
            for _ in range(tries):
                obs_pub.publish(wire.vector_message(state_vec, SPEC.state_labels, stamp))
                op.settle(0.2)
                if any(wire.stamp_key(a.header.stamp) == wire.stamp_key(stamp)
                       for a in op.actions):
                    return True
            return False
        assert not answered(1.0, tries=2)
        assert transition(Transition.TRANSITION_ACTIVATE) and state() == 'active'
        assert answered(2.0)
        # Sampling now (deterministic false): two stamps of the same state differ.
        assert answered(3.0) and answered(4.0)
        a3, a4 = (np.array(a.position) for a in op.actions[-2:])
        assert not np.allclose(a3, a4)
        # The speed limit applies at once.
        assert all(np.linalg.norm([t.twist.linear.x, t.twist.linear.y, t.twist.linear.z])
                   <= 0.2 + 1e-9 for t in op.twists[-2:])
        assert transition(Transition.TRANSITION_DEACTIVATE) and state() == 'inactive'
        assert not answered(5.0, tries=2)
        assert transition(Transition.TRANSITION_CLEANUP) and state() == 'unconfigured'
        op.destroy_node()
        assert policy.alive()
    assert 'configure failed' in policy.log_tail(300)


def test_outcomes_cancel_stop_and_twist(tmp_path):
    env = ros_environment()
    with ProcessGroup() as group:
        group.start('sim_bridge', {'task': 'fetch_reach', 'seed': 2,
                                   'max_episode_steps': 100000}, env=env, log_dir=tmp_path)
        group.start('policy_node', {'task': 'fetch_reach', 'max_speed': 0.5,
                                    'goal_timeout_steps': 20}, env=env, log_dir=tmp_path)
        op = Operator()
        params = AsyncParameterClient(op, 'policy_node')
        cancel = op.create_client(Trigger, 'cancel')
        far = np.array(SPEC.goal_high) - 0.01
        # Stopped: every command is zero, so the goal times out (20 states).
        op.stop_pub.publish(Bool(data=True))
        op.call(op.reset_client, Trigger.Request(), group, 'reset')
        op.publish_goal(far, wire.GOAL_QOS, group=group)
        wait_until(lambda: op.outcomes, 60.0, op.spin, group, 'an outcome')
        assert op.outcomes[0]['outcome'] == 'timed_out' and op.outcomes[0]['steps'] == 20
        assert op.actions and all(not np.any(a.position) for a in op.actions)
        assert op.twists and op.twists[-1].header.frame_id == 'world'
        assert not np.any([op.twists[-1].twist.linear.x, op.twists[-1].twist.linear.y])
        wait_until(lambda: params.services_are_ready(), 30.0, op.spin, group, 'param services')
        future = params.set_parameters([Parameter('goal_timeout_steps', value=1_000_000)])
        wait_until(future.done, 10.0, op.spin, group, 'set_parameters')
        assert future.result().results[0].successful
        # Replaced, then cancelled: after the cancel nothing is commanded any more.
        op.publish_goal(np.array(SPEC.goal_low) + 0.01, wire.GOAL_QOS, group=group)
        op.settle(0.3)
        op.publish_goal(far - 0.02, wire.GOAL_QOS, group=group)
        op.settle(0.3)
        reply = op.call(cancel, Trigger.Request(), group, 'cancel')
        assert reply.success
        wait_until(lambda: len(op.outcomes) >= 3, 10.0, op.spin, group, 'outcomes')
        assert [o['outcome'] for o in op.outcomes[1:3]] == ['replaced', 'cancelled']
        op.settle(0.5)
        count = len(op.actions)
        op.settle(0.6)  # sim_bridge re-sends its observation: no answer comes
        assert len(op.actions) == count
        # Released: the next goal is reached, with twists inside the speed limit.
        op.stop_pub.publish(Bool(data=False))
        op.call(op.reset_client, Trigger.Request(), group, 'reset')
        seen, twists = len(op.ends), len(op.twists)
        op.publish_goal(far, wire.GOAL_QOS, group=group)
        end = op.wait_end(seen, group)
        wait_until(lambda: len(op.outcomes) >= 4, 10.0, op.spin, group, 'outcome')
        assert end['success'] and op.outcomes[3]['outcome'] == 'reached'
        # Each topic is its own writer: the episode's twists may come after its outcome.
        wait_until(lambda: len(op.twists) > twists, 10.0, op.spin, group, 'its twists')
        speeds = [np.linalg.norm([t.twist.linear.x, t.twist.linear.y, t.twist.linear.z])
                  for t in op.twists[twists:]]
        assert max(speeds) <= 0.5 + 1e-9 and max(speeds) > 0.05
        assert op.grippers
        op.destroy_node()


def test_policy_reaches_from_the_standard_topics_alone(tmp_path):
    env = ros_environment()
    with ProcessGroup() as group:
        group.start('sim_bridge', {'task': 'fetch_reach', 'seed': 8}, env=env,
                    log_dir=tmp_path)
        group.start('policy_node', {'task': 'fetch_reach',
                                    'observation_source': 'standard_topics'},
                    env=env, log_dir=tmp_path)
        op = Operator()
        wait_until(lambda: op.count_subscribers('/ee_pose') >= 2
                   and op.count_subscribers('/observation') == 1, 60.0, op.spin, group,
                   'policy_node on ee_pose, not on observation')
        results = []
        for goal in np.random.default_rng(5).uniform(SPEC.goal_low, SPEC.goal_high, (4, 3)):
            op.call(op.reset_client, Trigger.Request(), group, 'reset')
            seen = len(op.ends)
            op.publish_goal(goal, wire.GOAL_QOS, group=group)
            results.append(op.wait_end(seen, group))
        op.destroy_node()
    assert sum(r['success'] for r in results) >= 3, results


def test_out_of_range_parameters_stop_the_nodes_at_start_with_the_range():
    for module, arg, text in (('sim_bridge.node', 'rate:=-1.0', 'rate out of range'),
                              ('dnce_ros.nodes.policy_node', 'max_speed:=50.0',
                               'max_speed out of range')):
        proc = subprocess.run([sys.executable, '-m', module, '--ros-args', '-p', arg],
                              env=ros_environment(), capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert text in proc.stderr and 'Max: ' in proc.stderr, proc.stderr
