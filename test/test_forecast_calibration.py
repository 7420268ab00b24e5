"""The P(reach) calibration map: the fit on a problem of known P, its file, old files, its use."""
import json

import numpy as np
import pytest
from safetensors.numpy import save_file

from dnce_ros.control import forecast as fc
from dnce_ros.control.policy import default_checkpoint
from sim_bridge.tasks import get_spec
from training import checkpoint as ckpt
from training.calibration import reliability
from test_forecast import FakeNode

MAZE = get_spec('maze2d_stochastic')
# P(reach) = sigmoid(0.4 + 1.2 log Q - 0.6 distance): a logistic in two features.
TRUTH = {'log_q': 1.2, 'goal_distance': -0.6}


def draw(n, rng):
    values = {'log_q': rng.normal(0.0, 1.5, n), 'goal_distance': rng.uniform(0.0, 8.0, n)}
    p = 1 / (1 + np.exp(-(0.4 + sum(TRUTH[f] * values[f] for f in TRUTH) + 0.6 * 4.0)))
    return values, p, rng.random(n) < p


def test_the_fit_recovers_a_known_two_feature_probability():
    rng = np.random.default_rng(7)
    values, _, success = draw(6000, rng)
    cal = fc.CalibrationMap.fit_features(values, success, ('log_q', 'goal_distance'), seed=1)
    # The index is the logistic's: per unit of each feature, the true coefficients.
    per_unit = cal.weight / cal.scale
    np.testing.assert_allclose(per_unit, [TRUTH['log_q'], TRUTH['goal_distance']], rtol=0.12)
    fresh, truth, outcome = draw(6000, rng)
    predicted = cal.predict(fresh)
    assert np.mean(np.abs(predicted - truth)) < 0.03
    assert reliability(predicted, outcome)['ece'] < 0.03
    assert 'l2' in cal.meta and cal.meta['pairs'] == 6000
    # Monotone: P never falls as log Q grows, nor rises as the goal gets farther.
    grid = np.linspace(-6, 6, 50)
    assert np.all(np.diff(cal.predict({'log_q': grid, 'goal_distance': np.full(50, 3.0)}))
                  >= 0)
    assert np.all(np.diff(cal.predict({'log_q': np.zeros(50),
                                       'goal_distance': np.linspace(0, 9, 50)})) <= 0)


def test_a_feature_against_its_direction_gets_no_weight():
    rng = np.random.default_rng(2)
    values, _, success = draw(4000, rng)
    # Success rises with the distance here: the map may not follow (goal_distance is <= 0).
    values = {'log_q': values['log_q'], 'goal_distance': -values['goal_distance']}
    cal = fc.CalibrationMap.fit_features(values, success, ('log_q', 'goal_distance'))
    assert cal.weight[1] == 0.0 and cal.weight[0] > 0


def test_too_few_failures_give_a_constant_map():
    values = {'log_q': np.linspace(0, 1, 50), 'goal_distance': np.linspace(0, 1, 50)}
    success = np.ones(50, bool)
    success[:3] = False
    cal = fc.CalibrationMap.fit_features(values, success, ('log_q', 'goal_distance'))
    assert 'constant' in cal.meta['index'] and np.all(cal.weight == 0)
    assert cal.predict(values) == pytest.approx(np.full(50, (47 + 0.5) / 51))


def test_the_map_file_round_trips_and_the_one_row_path_agrees(tmp_path):
    rng = np.random.default_rng(4)
    values, _, success = draw(3000, rng)
    cal = fc.CalibrationMap.fit_features(values, success, ('log_q', 'goal_distance'),
                                         meta={'task': 'maze2d_stochastic'})
    path = tmp_path / 'm.calibration.json'
    cal.save(path)
    data = json.loads(path.read_text())
    assert data['format'] == 'dnce_reach_calibration/2'
    assert data['features'] == ['log_q', 'goal_distance'] and len(data['weight']) == 2
    again = fc.CalibrationMap.load(path)
    fresh = draw(200, rng)[0]
    # Far outside what the fit saw too (clipped to its 1st..99th percentiles).
    fresh['log_q'][:2] = [-1e3, 1e3]
    np.testing.assert_allclose(again.predict(fresh), cal.predict(fresh))
    pairs = zip(fresh['log_q'], fresh['goal_distance'])
    one = [again.probability_one([q, d]) for q, d in pairs]
    np.testing.assert_allclose(one, cal.predict(fresh), atol=1e-12)
    assert again.meta['task'] == 'maze2d_stochastic'
    # A 1-D map of log Q keeps its old call: map(log_q).
    knots = fc.CalibrationMap([-1.0, 1.0], [0.2, 0.8])
    knots.save(path)
    assert fc.CalibrationMap.load(path)(0.0) == pytest.approx(0.5)


def test_a_first_format_map_is_still_read_as_knots_of_log_q(tmp_path):
    path = tmp_path / 'old.calibration.json'
    path.write_text(json.dumps({'format': 'dnce_reach_calibration/1', 'feature': 'log_q',
                                'task': 'maze2d_stochastic', 'log_q': [-2.0, 0.0, 3.0],
                                'probability': [0.1, 0.4, 0.9]}))
    old = fc.CalibrationMap.load(path)
    assert old.features == ('log_q',) and old.meta['read_from'] == 'dnce_reach_calibration/1'
    log_q = np.array([-5.0, -1.0, 1.5, 9.0])
    np.testing.assert_allclose(old(log_q), np.interp(log_q, [-2, 0, 3], [0.1, 0.4, 0.9]))
    assert old.probability_one([1.5]) == pytest.approx(0.65)


@pytest.mark.parametrize('content, problem', [
    ({'format': 'dnce_reach_calibration/3', 'task': 'maze2d_stochastic'},
     r"format 'dnce_reach_calibration/3'.*`dnce forecast --task maze2d_stochastic "
     r"--calibrate`"),
    ({'format': 'dnce_reach_calibration/2', 'task': 'fetch_reach', 'features': ['log_q', 'x'],
      'weight': [1, 1], 'score_knots': [0], 'probability': [0.5]},
     r"feature\(s\) \['x'\].*`dnce forecast --task fetch_reach --calibrate`"),
    ({'format': 'dnce_reach_calibration/2', 'features': ['log_q', 'goal_distance'],
      'weight': [1.0, 0.5], 'score_knots': [0], 'probability': [0.5]},
     r"weights of \['goal_distance'\] have the sign"),
    ({'format': 'dnce_reach_calibration/2', 'features': ['log_q', 'goal_distance'],
      'weight': None, 'score_knots': [0], 'probability': [0.5]}, 'needs their weights'),
    ({'format': 'dnce_reach_calibration/2', 'features': ['log_q'], 'probability': [0.5]},
     "no 'score_knots'"),
])
def test_a_map_this_version_cannot_use_is_refused_naming_the_refit(tmp_path, content, problem):
    path = tmp_path / 'bad.calibration.json'
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=problem):
        fc.CalibrationMap.load(path)


def _maze_checkpoint(tmp_path):
    tensors, meta = ckpt.read_numpy(str(default_checkpoint('maze2d_stochastic')))
    path = tmp_path / 'maze.safetensors'
    save_file(tensors, str(path), metadata={k: json.dumps(v) for k, v in meta.items()})
    return str(path), meta


def test_the_forecaster_feeds_the_map_its_own_features(tmp_path):
    path, meta = _maze_checkpoint(tmp_path)
    rng = np.random.default_rng(5)
    values, _, success = draw(2000, rng)
    fc.CalibrationMap.fit_features(
        values, success, ('log_q', 'goal_distance'),
        meta={'checkpoint_counters': meta['counters']}).save(fc.calibration_path(path))
    forecaster, warnings = fc.load_forecaster(path, MAZE)
    assert warnings == [] and forecaster.calibration.features == ('log_q', 'goal_distance')
    states = rng.uniform(0, 11, (20, 2))
    goals = rng.uniform(0, 11, (20, 2))
    actions = rng.uniform(-1, 1, (20, 2))
    *summary, batch_p = forecaster.batch(states, actions, goals)
    features = forecaster.features(states, goals, summary)
    np.testing.assert_allclose(features['goal_distance'], np.linalg.norm(states - goals, axis=1))
    for i in range(20):  # policy_node's one-row path gives the batch's P
        folded = forecaster.fold(goals[i])
        assert forecaster.goal_distance(states[i], folded) == pytest.approx(
            features['goal_distance'][i])
        forecast = forecaster.forecast(states[i], actions[i], folded)
        assert forecast.probability == pytest.approx(batch_p[i], abs=1e-6)
        assert forecast.log_q == pytest.approx(summary[-1][i], abs=1e-4)
    # Farther goal, same log Q: not more likely.
    near, far = forecaster.fold([5.0, 5.0]), forecaster.fold([9.0, 9.0])
    assert (forecaster.calibration.probability_one([0.0, forecaster.goal_distance([5, 4], far)])
            <= forecaster.calibration.probability_one(
                [0.0, forecaster.goal_distance([5, 4], near)]))


def test_the_shipped_maps_load_and_describe_their_checkpoints():
    for task in ('fetch_reach', 'maze2d_stochastic'):
        path = str(default_checkpoint(task))
        forecaster, warnings = fc.load_forecaster(path, get_spec(task))
        assert warnings == [] and forecaster.calibration is not None, warnings
        data = json.loads(fc.calibration_path(path).read_text())
        assert data['format'] == fc.CALIBRATION_FORMAT
        assert 'validation' in data and data['command'].startswith(
            f'dnce forecast --task {task} --calibrate')


def test_policy_nodes_forecast_path_publishes_the_maps_probability(tmp_path):
    import time

    from dnce_ros.control.policy import load_actor
    from dnce_ros.nodes.reach_forecast import ReachForecastOutlet
    from sim_bridge import wire
    path, meta = _maze_checkpoint(tmp_path)
    # P(reach) falls with the distance only: near goals pass, far ones are refused.
    fc.CalibrationMap([-1.0, 1.0], [0.05, 0.95], {'checkpoint_counters': meta['counters']},
                      ('log_q', 'goal_distance'), mean=[0.0, 3.0], scale=[1.0, 1.0],
                      weight=[0.0, -1.0]).save(fc.calibration_path(path))
    actor = load_actor(path, MAZE)
    node = FakeNode(reject_unreachable=True)
    outlet = ReachForecastOutlet(node, MAZE, path, lambda obs: actor(obs, True))
    try:
        state = np.array([1.5, 1.5])
        outlet.observe(state)
        assert outlet.check_goal([2.0, 1.5, 0.0])       # 0.5 away: P 0.95
        assert not outlet.check_goal([9.5, 9.5, 0.0])   # 11.3 away: P 0.05, refused
        outlet.new_goal([2.0, 1.5, 0.0], wire.time_from_seconds(0))
        outlet.after_action(state, actor(np.r_[state, 2.0, 1.5][None])[0],
                            wire.time_from_seconds(1))
        deadline = time.monotonic() + 5
        while outlet.published < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        msg = node.published['reach_forecast'][0]
        forecast = fc.forecast_from_fields(msg.name, msg.position, MAZE.control_dt)
        assert forecast.probability == pytest.approx(0.95)
        assert outlet.refused == 1
    finally:
        outlet.close()
