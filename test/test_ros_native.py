"""The plain-Python parts of issue 13: goal readers, frames, safety, outcomes, twists, remaps."""
import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from std_msgs.msg import Bool

from sim_bridge import wire
from sim_bridge.session import HeldAction, SimSession
from sim_bridge.tasks import get_spec
from dnce_ros.control.commands import (GoalTracker, StandardTopicsObserver, Workspace,
                                       achieved_position, approaches_directly, final_approach,
                                       twist_command)
from dnce_ros.control.controller import PolicyController
from dnce_ros.orchestration import learn
from dnce_ros.orchestration.processes import clock_topic, node_command

SPEC = get_spec('fetch_reach')


class FakeNode:
    """Records the subscriptions a helper creates, so their callbacks can be driven."""

    def __init__(self):
        self.subs = []

    def create_subscription(self, msg_type, topic, callback, qos, raw=False):
        self.subs.append((topic, callback, qos))
        return len(self.subs) - 1


def test_any_qos_goal_readers_match_every_writer_and_drop_only_the_twin_copy():
    node, got = FakeNode(), []
    sub = wire.AnyQosSubscription(node, PoseStamped, 'goal', got.append)
    (_, best_effort, q0), (_, latched, q1) = node.subs
    assert q0.reliability == wire.ReliabilityPolicy.BEST_EFFORT
    assert q0.durability == wire.DurabilityPolicy.VOLATILE
    assert q1.reliability == wire.ReliabilityPolicy.RELIABLE
    assert q1.durability == wire.DurabilityPolicy.TRANSIENT_LOCAL
    goal = wire.pose_message((1.3, 0.7, 0.5), wire.time_from_seconds(1))
    same = wire.pose_message((1.3, 0.7, 0.5), wire.time_from_seconds(1))
    best_effort(goal)
    latched(same)          # the reliable transient-local writer's second copy: dropped
    best_effort(goal)      # sent again by the user: a real repeat, delivered
    latched(wire.pose_message((1.3, 0.7, 0.6), wire.time_from_seconds(1)))
    assert len(got) == 3 and sub.duplicates == 1


def test_latched_bool_reader_delivers_each_stop_once():
    node, got = FakeNode(), []
    wire.AnyQosSubscription(node, Bool, 'stop', got.append)
    (_, a, _), (_, b, _) = node.subs
    b(Bool(data=True))
    a(Bool(data=True))
    a(Bool(data=False))
    assert [m.data for m in got] == [True, False]


def test_goals_in_the_base_frame_are_moved_into_world():
    frame, origin = wire.base_frame('fetch_reach')
    msg = wire.pose_message((0.65, 0.0, 0.5), wire.time_from_seconds(0), frame=frame)
    np.testing.assert_allclose(wire.goal_position_from_pose(msg, 'fetch_reach'),
                               np.add(origin, (0.65, 0.0, 0.5)))
    with pytest.raises(ValueError, match="expected 'world' or 'base_link'"):
        wire.goal_position_from_pose(wire.pose_message((0, 0, 0), wire.time_from_seconds(0),
                                                       frame='map'), 'fetch_reach')
    with pytest.raises(ValueError, match="expected 'world'$"):
        wire.goal_position_from_pose(msg, 'maze2d_stochastic')  # no base frame there


@pytest.mark.parametrize('task, body', [('fetch_reach', 'robot0:base_link'),
                                        ('sawyer_push', 'right_arm_base_link')])
def test_base_frames_are_the_models_fixed_transforms(task, body):
    session = SimSession(task, seed=0)
    data = session.env._env.data
    _, origin = wire.base_frame(task)
    np.testing.assert_allclose(data.body(body).xpos, origin, atol=1e-3)
    np.testing.assert_allclose(data.body(body).xquat, [1, 0, 0, 0], atol=1e-6)


def test_held_action_goes_stale_once_and_resumes_on_a_fresh_one():
    held = HeldAction(4, timeout=0.5)
    assert held.current(0.0)[0].tolist() == [0, 0, 0, 0]
    held.set(np.ones(4), now=10.0)
    np.testing.assert_array_equal(held.current(10.4)[0], np.ones(4))
    action, went = held.current(10.6)
    assert went and not action.any()
    assert held.current(11.0)[1] is False and held.expiries == 1
    held.set(-np.ones(4), now=11.1)
    np.testing.assert_array_equal(held.current(11.2)[0], -np.ones(4))
    held.timeout = 0.0  # never stale
    np.testing.assert_array_equal(held.current(99.0)[0], -np.ones(4))


def test_goal_tracker_decides_one_outcome_per_goal():
    tracker = GoalTracker(SPEC, timeout_steps=3)
    far_state = np.zeros(10)
    goal = np.add(SPEC.goal_low, SPEC.goal_high) / 2
    assert tracker.new_goal(goal) is None
    assert tracker.observe(far_state, 1) is None
    assert tracker.observe(far_state, 1) is None  # a re-sent state: not counted
    assert tracker.observe(far_state, 2) is None
    out = tracker.observe(far_state, 3)
    assert out.outcome == 'timed_out' and out.steps == 3
    assert tracker.observe(far_state, 4) is None  # decided once
    tracker.new_goal(goal)
    assert tracker.new_goal(goal + 0.01).outcome == 'replaced'
    at_goal = np.r_[goal + 0.01 + [0.0, 0.0, 0.03], np.zeros(7)]
    reached = tracker.observe(at_goal, 5)
    assert reached.outcome == 'reached' and reached.final_distance == pytest.approx(0.03)
    assert tracker.cancel() is None
    tracker.new_goal(goal)
    assert tracker.cancel().outcome == 'cancelled'
    assert tracker.counts == {'reached': 1, 'timed_out': 1, 'cancelled': 1, 'replaced': 1}


def test_achieved_position_reads_the_goal_point_of_each_family():
    push = get_spec('fetch_push')
    state = np.arange(25.0)
    np.testing.assert_array_equal(achieved_position(push, state), [3, 4, 5])  # the block
    toy = get_spec('toy_trap')
    np.testing.assert_array_equal(achieved_position(toy, np.eye(4)[2]), toy.goal_nodes[2])
    # An image task's outcomes are judged on its state task's vector (sim_bridge's
    # observation), the block for fetch_push_image; a goal far away is not reached at once.
    image = get_spec('fetch_push_image')
    np.testing.assert_array_equal(achieved_position(image, state), [3, 4, 5])
    tracker = GoalTracker(image, timeout_steps=5)
    tracker.new_goal([3.0, 4.0, 6.0])
    assert tracker.observe(state, 1) is None and tracker.distance == pytest.approx(1.0)
    near = state.copy()
    near[5] = 5.96
    assert tracker.observe(near, 2).outcome == 'reached'


def test_twist_is_the_action_in_metres_per_second_clamped_to_speed_and_box():
    ws = Workspace.around_goals(SPEC, max_speed=10.0)
    centre = np.add(SPEC.goal_low, SPEC.goal_high) / 2
    v = twist_command(SPEC, np.array([0.4, -0.2, 0.0, 1.0]), centre, ws)
    np.testing.assert_allclose(v, [0.4 * 0.05 / 0.04, -0.2 * 0.05 / 0.04, 0.0])
    slow = Workspace.around_goals(SPEC, max_speed=0.5)
    v = twist_command(SPEC, np.array([1.0, 1.0, 0.0, 0.0]), centre, slow)
    assert np.linalg.norm(v) == pytest.approx(0.5) and v[0] == pytest.approx(v[1])
    # At the box's upper x face: no further out, but back in is allowed.
    edge = centre.copy()
    edge[0] = ws.high[0]
    assert twist_command(SPEC, np.array([1.0, 0, 0, 0]), edge, ws)[0] == 0.0
    assert twist_command(SPEC, np.array([-1.0, 0, 0, 0]), edge, ws)[0] < 0.0
    # Near the face: limited to what one control period can cover.
    near = centre.copy()
    near[2] = ws.low[2] + 0.01
    assert twist_command(SPEC, np.array([0, 0, -1.0, 0]), near, ws)[2] == pytest.approx(
        -0.01 / SPEC.control_dt)
    assert twist_command(get_spec('toy_trap'), np.array([1.0, 0.0]), centre, ws) is None
    assert Workspace.around_goals(SPEC, 1.0, low=[1, 1], high=[2, 2, 2]).problem()
    assert 'below' in Workspace.around_goals(SPEC, 1.0, low=[1, 1, 3], high=[2, 2, 2]).problem()


def test_a_goal_stamped_just_ahead_waits_for_the_state_of_its_time():
    from dnce_ros.control.policy import default_checkpoint, load_actor
    actor = load_actor(default_checkpoint('fetch_reach'), SPEC)
    c = PolicyController(SPEC, actor, True, 0, Workspace.around_goals(SPEC, 1.0))
    dt = round(SPEC.control_dt * 1e9)
    old, new = np.array(SPEC.goal_high) - 0.01, np.array(SPEC.goal_low) + 0.01
    at_old = np.r_[old + 0.01, np.zeros(7)]   # within the success radius of the old goal
    away = np.r_[new, np.zeros(7)]
    started = c.set_goal(old, 0)              # unstamped, no state yet: at once
    assert started.replaced is None and c.command(away, 10 * dt).outcome is None
    # The sim's next episode: its goal is stamped with its first observation's stamp, and
    # arrives before the previous episode's last state (stamp 11 dt) has been answered.
    assert c.set_goal(new, 12 * dt) is None
    last = c.command(at_old, 11 * dt)
    assert last.outcome.outcome == 'reached' and last.started is None  # judged on its own goal
    first = c.command(at_old, 12 * dt)
    assert first.started is not None and first.started.replaced is None  # old was reached
    np.testing.assert_array_equal(c.policy.goal_position, new)
    obs = np.concatenate([at_old, SPEC.goal_from_position(new)])[None]
    np.testing.assert_allclose(first.action, actor(obs, True)[0], atol=1e-6)
    # Stamped in the past, unstamped, or far ahead (another clock): at once.
    for key in (5 * dt, 0, 10**18):
        assert c.set_goal(old, key) is not None
    # Superseded while waiting: the waiting goal never starts.
    assert c.set_goal(new, 13 * dt) is None
    assert c.set_goal(old, 0).position.tolist() == old.tolist()
    assert c.command(at_old, 13 * dt).started is None
    with pytest.raises(ValueError, match='not finite'):
        c.set_goal(np.array([np.nan, 0, 0]), 14 * dt)


def test_final_approach_steps_onto_the_goal_only_inside_its_radius():
    goal = np.array([1.30, 0.70, 0.50])
    state = np.r_[goal + [0.02, -0.01, 0.0], np.zeros(7)]
    action = np.array([0.1, 0.2, 0.3, 0.9])
    # 2 cm / 1 cm off at 0.05 m per unit action: (-0.4, 0.2, 0); the gripper channel stays.
    np.testing.assert_allclose(final_approach(SPEC, action, state, goal, 0.05),
                               [-0.4, 0.2, 0.0, 0.9])
    np.testing.assert_array_equal(final_approach(SPEC, action, state, goal, 0.02), action)
    np.testing.assert_array_equal(final_approach(SPEC, action, state, goal, 0.0), action)
    assert approaches_directly(SPEC) and approaches_directly(get_spec('maze2d_stochastic'))
    for other in ('fetch_push', 'sawyer_push', 'sawyer_bin', 'toy_trap'):
        assert not approaches_directly(get_spec(other))  # the goal point is not the effector
    push = get_spec('fetch_push')
    np.testing.assert_array_equal(final_approach(push, action, np.zeros(25), goal, 1.0), action)


def test_final_approach_ends_fetch_reach_at_the_pose_where_the_policy_alone_does_not():
    from dnce_ros.control.policy import default_checkpoint, load_actor
    from sim_bridge import tasks
    actor = load_actor(default_checkpoint('fetch_reach'), SPEC)
    env = tasks.make('fetch_reach')
    ends = {}
    for radius in (0.0, 0.05):
        c = PolicyController(SPEC, actor, True, 0, Workspace.around_goals(SPEC, 1.0),
                             final_approach_radius=radius)
        distances = []
        for episode in range(5):
            obs, _ = env.reset(seed=500 + episode)
            c.set_goal(env.goal_position)
            for step in range(SPEC.episode_steps):
                obs, *_ = env.step(c.command(obs[:SPEC.state_dim], step).action)
            distances.append(env.goal_distance())
        ends[radius] = np.median(distances)
    assert ends[0.05] < 0.005 < 0.015 < ends[0.0]


def test_controller_zeroes_commands_when_stopped_and_sends_none_without_a_goal():
    from dnce_ros.control.policy import default_checkpoint, load_actor
    actor = load_actor(default_checkpoint('fetch_reach'), SPEC)
    c = PolicyController(SPEC, actor, True, 0, Workspace.around_goals(SPEC, 1.0))
    state = np.r_[np.add(SPEC.goal_low, SPEC.goal_high) / 2, np.zeros(7)]
    assert c.command(state, 1) is None
    c.set_goal(np.array(SPEC.goal_high) - 0.01)
    moving = c.command(state, 2)
    assert np.abs(moving.action).max() > 0.1 and moving.gripper is not None
    c.stopped = True
    stopped = c.command(state, 3)
    assert not stopped.action.any() and not stopped.twist.any()
    assert c.cancel().outcome == 'cancelled' and c.command(state, 4) is None


def test_standard_topics_rebuild_the_fetch_reach_state():
    session = SimSession('fetch_reach', seed=1)
    session.set_goal(np.array(SPEC.goal_high) - 0.02)
    observer = StandardTopicsObserver(SPEC)
    rng = np.random.default_rng(0)
    for step in range(5):
        key = round(session.sim_time * 1e9)
        names, pos, vel = session.env.joint_states()
        assert observer.add_joints(key, names, pos, vel) is None  # waits for ee_pose
        got_key, state = observer.add_pose(key, session.env.ee_position())
        truth = session.state()
        assert got_key == key
        np.testing.assert_allclose(state[:5], truth[:5], atol=1e-9)      # positions
        np.testing.assert_allclose(state[8:], truth[8:], atol=1e-9)      # finger velocities
        np.testing.assert_allclose(state[5:8], truth[5:8], atol=0.01)    # finite differences
        if session.step(rng.uniform(-0.3, 0.3, 4)) is not None:
            break
    with pytest.raises(ValueError, match='no joint named'):
        observer.add_joints(0, ['a', 'b'], [0.0, 0.0], [])
    with pytest.raises(ValueError, match="supports fetch_reach, not fetch_push"):
        StandardTopicsObserver(get_spec('fetch_push'))


def test_each_robots_clock_is_remapped_into_its_namespace():
    cmd = node_command('sim_bridge', {'task': 'fetch_reach', 'auto_reset': True}, '/robot_3')
    assert cmd[cmd.index('-r') + 1] == '__ns:=/robot_3'
    assert '/clock:=/robot_3/clock' in cmd and 'auto_reset:=true' in cmd
    assert '/clock:=' not in ' '.join(node_command('policy_node', {}, ''))
    assert clock_topic('robot_1/') == '/robot_1/clock' and clock_topic('/') == '/clock'


def test_dnce_learn_robots_run_full_episodes(monkeypatch):
    started = []

    class Group:
        def start(self, executable, params, **kwargs):
            started.append((executable, params, kwargs['namespace']))
    learn.start_robots(Group(), 'fetch_reach', 2, 'actor.safetensors', 0, {}, None)
    sims = [params for exe, params, _ in started if exe == 'sim_bridge']
    assert len(sims) == 2 and all(p['end_on_success'] is False for p in sims)
