"""Message conversion and validation, without a running ROS graph."""
import math

import numpy as np
import pytest

from sim_bridge import wire
from sim_bridge.tasks import get_spec


def test_vector_round_trip_keeps_labels_and_stamp():
    spec = get_spec('fetch_reach')
    values = np.arange(spec.state_dim) * 0.5
    stamp = wire.time_from_seconds(12.34)
    msg = wire.vector_message(values, spec.state_labels, stamp)
    assert list(msg.name) == list(spec.state_labels)
    assert wire.stamp_key(msg.header.stamp) == 12_340_000_000
    np.testing.assert_array_equal(
        wire.vector_from_message(msg, spec.state_dim, 'observation'), values)


def test_wrong_length_names_expected_and_received_sizes():
    msg = wire.vector_message(np.zeros(7), ['x'] * 7, wire.time_from_seconds(0))
    with pytest.raises(ValueError, match='observation has 7 values, expected 10'):
        wire.vector_from_message(msg, 10, 'observation')


def test_non_finite_vector_is_refused():
    msg = wire.vector_message([0.0, math.nan], ['a', 'b'], wire.time_from_seconds(0))
    with pytest.raises(ValueError, match='non-finite'):
        wire.vector_from_message(msg, 2, 'action')


@pytest.mark.parametrize('position', [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf)])
def test_non_finite_goal_is_refused(position):
    msg = wire.pose_message((0, 0, 0), wire.time_from_seconds(0))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, position)
    with pytest.raises(ValueError, match='not finite'):
        wire.goal_position_from_pose(msg)


@pytest.mark.parametrize('frame', ['map', '', 'base_link'])
def test_goal_in_other_frame_is_refused(frame):
    msg = wire.pose_message((1, 2, 3), wire.time_from_seconds(0), frame=frame)
    with pytest.raises(ValueError, match=f"goal frame is {frame!r}, expected 'world'"):
        wire.goal_position_from_pose(msg)


def test_goal_position_is_read_from_a_world_pose():
    msg = wire.pose_message((1.25, 0.5, 0.75), wire.time_from_seconds(3))
    np.testing.assert_array_equal(wire.goal_position_from_pose(msg), [1.25, 0.5, 0.75])


def test_stamps_are_exact_in_nanoseconds():
    for seconds in (0.04 * k for k in range(1, 500)):
        stamp = wire.time_from_seconds(seconds)
        assert stamp.nanosec < 1_000_000_000
        assert wire.stamp_key(stamp) == round(seconds * 1e9)


def test_episode_end_round_trip():
    msg = wire.episode_end_message(wire.time_from_seconds(2.0), 3, 17, True,
                                   'success', 0.0312)
    parsed = wire.parse_episode_end(msg)
    assert parsed == {'stamp': 2_000_000_000, 'episode': 3, 'steps': 17, 'success': True,
                      'reason': 'success', 'final_distance': 0.0312}


def test_goal_outside_goal_space_names_the_bounds():
    spec = get_spec('fetch_reach')
    problem = spec.goal_position_problem((5.0, spec.goal_low[1], spec.goal_low[2]))
    assert problem.startswith('goal outside the goal space: x=5.000 not in [')
    assert spec.goal_position_problem(np.add(spec.goal_low, spec.goal_high) / 2) is None
