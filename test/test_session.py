"""The simulation session of sim_bridge, without ROS."""
import numpy as np
import pytest

from sim_bridge.session import SimSession


def test_episode_waits_for_a_goal_then_ends_on_success():
    session = SimSession('fetch_reach', seed=3)
    assert not session.running
    with pytest.raises(RuntimeError, match='no episode is running'):
        session.step(np.zeros(4))
    grip = session.env.goal_point_position()
    session.set_goal(grip + [0.0, 0.0, 0.01])  # already within 5 cm
    assert session.running
    end = session.step(np.zeros(4))
    assert (end.success, end.reason, end.steps, end.episode) == (True, 'success', 1, 0)
    assert not session.running
    assert session.sim_time == pytest.approx(session.spec.control_dt)


def test_time_limit_ends_the_episode_and_auto_reset_restarts():
    session = SimSession('fetch_reach', seed=0, max_episode_steps=5, auto_reset=True,
                         sample_goals=True)
    far = np.array(session.spec.goal_high)
    session.set_goal(far)
    ends = [session.step(np.zeros(4)) for _ in range(5)]
    assert ends[:4] == [None] * 4
    assert ends[4].reason == 'time_limit' and not ends[4].success and ends[4].steps == 5
    assert session.running and session.steps == 0 and session.episode == 1


def test_goal_out_of_bounds_is_refused_and_the_old_goal_kept():
    session = SimSession('fetch_reach', seed=0)
    good = np.add(session.spec.goal_low, session.spec.goal_high) / 2
    session.set_goal(good)
    with pytest.raises(ValueError, match='outside the goal space'):
        session.set_goal((0.0, 0.0, 0.0))
    np.testing.assert_allclose(session.goal_position, good)


def test_reset_ends_a_running_episode_and_is_reproducible():
    session = SimSession('fetch_reach', seed=7)
    session.set_goal(np.array(session.spec.goal_high) - 0.01)
    for _ in range(3):
        session.step(np.ones(4))
    end = session.reset()
    assert end.reason == 'reset' and end.steps == 3
    assert not session.running
    other = SimSession('fetch_reach', seed=7)
    other.reset()
    np.testing.assert_allclose(session.state(), other.state())
