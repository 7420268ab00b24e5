"""Relabelling follows the truncated geometric law; episodes stay whole and distinct."""
import numpy as np
import pytest
from scipy import stats

from training.replay import EpisodeReplay, sample_future_offsets, sample_uniform_offsets
from training.transitions import sample_with_steps


def truncated_geometric(n: int, gamma: float) -> np.ndarray:
    """P(dt = m) for m = 1..n, proportional to gamma^m."""
    p = gamma ** np.arange(1, n + 1)
    return p / p.sum()


def chi_square_p(counts: np.ndarray, probs: np.ndarray) -> float:
    return stats.chisquare(counts, probs * counts.sum()).pvalue


@pytest.mark.parametrize('n,gamma', [(1, 0.99), (20, 0.9), (50, 0.99), (200, 0.95)])
def test_offsets_follow_the_truncated_geometric(n, gamma):
    rng = np.random.default_rng(n)
    offsets = sample_future_offsets(np.full(40_000, n), gamma, rng)
    assert offsets.min() >= 1 and offsets.max() <= n
    if n > 1:
        counts = np.bincount(offsets, minlength=n + 1)[1:]
        assert chi_square_p(counts, truncated_geometric(n, gamma)) > 1e-3


@pytest.mark.parametrize('n', [1, 7, 50])
def test_uniform_offsets_are_uniform_on_the_rest_of_the_episode(n):
    # HER's 'future' strategy and GCSL: every later step alike.
    offsets = sample_uniform_offsets(np.full(30_000, n), np.random.default_rng(n))
    assert offsets.min() >= 1 and offsets.max() <= n
    if n > 1:
        counts = np.bincount(offsets, minlength=n + 1)[1:]
        assert chi_square_p(counts, np.full(n, 1.0 / n)) > 1e-3


def test_uniform_hindsight_of_the_replay_and_of_sample_with_steps():
    # Episodes of 10 steps: t uniform on 0..9, dt | t uniform on 1..10-t.
    steps = 10
    replay = make_replay([steps] * 64)
    rng = np.random.default_rng(2)
    offsets = np.concatenate([replay.sample(64, 0.8, rng, hindsight='uniform')['offset']
                              for _ in range(600)])
    law = sum(np.pad(np.full(steps - t, 1.0 / (steps - t)), (0, t)) for t in range(steps))
    counts = np.bincount(offsets, minlength=steps + 1)[1:]
    assert chi_square_p(counts, law / steps) > 1e-3
    # sample_with_steps draws the same rows and offsets as the replay, and s_{t+1} beside them.
    plain = replay.sample(64, 0.8, np.random.default_rng(5), hindsight='uniform')
    batch = sample_with_steps(replay, 64, 0.8, np.random.default_rng(5), 1, 'uniform')
    for key in plain:
        np.testing.assert_array_equal(batch[key], plain[key])
    np.testing.assert_array_equal(batch['next_state'][:, 1], batch['state'][:, 1] + 1)
    with pytest.raises(ValueError, match='geometric, uniform'):
        replay.sample(4, 0.8, rng, hindsight='final')


def make_replay(episode_lengths, capacity=None, state_dim=2):
    """Episode e, step t has state (e, t) and action (e, t): every row says where it is from."""
    capacity = capacity or sum(n + 1 for n in episode_lengths)
    replay = EpisodeReplay(state_dim, 2, capacity)
    for e, steps in enumerate(episode_lengths):
        states = np.stack([np.full(steps + 1, e), np.arange(steps + 1)], 1).astype(np.float32)
        replay.add_episode(states, states[:-1].copy())
    return replay


def test_sampled_rows_stay_in_their_episode_and_batches_use_distinct_episodes():
    lengths = [5, 17, 50, 3, 1, 40] * 50
    replay = make_replay(lengths)
    rng = np.random.default_rng(0)
    for _ in range(20):
        batch = replay.sample(256, 0.99, rng)
        episode, t = batch['state'][:, 0], batch['state'][:, 1]
        assert len(np.unique(episode)) == 256  # 300 episodes: no episode twice
        np.testing.assert_array_equal(batch['future_state'][:, 0], episode)
        np.testing.assert_array_equal(batch['future_state'][:, 1], t + batch['offset'])
        np.testing.assert_array_equal(batch['action'], batch['state'])
        steps = np.array(lengths)[episode.astype(int)]
        assert (t < steps).all() and (batch['offset'] >= 1).all()
        assert (t + batch['offset'] <= steps).all()


def test_offsets_of_the_replay_follow_the_within_episode_law():
    # All episodes of 10 steps: t is uniform on 0..9 and dt | t truncated geometric on 1..10-t.
    gamma, steps = 0.8, 10
    replay = make_replay([steps] * 64)
    rng = np.random.default_rng(1)
    offsets = np.concatenate([replay.sample(64, gamma, rng)['offset'] for _ in range(600)])
    law = sum(np.pad(truncated_geometric(steps - t, gamma), (0, t)) for t in range(steps))
    counts = np.bincount(offsets, minlength=steps + 1)[1:]
    assert chi_square_p(counts, law / steps) > 1e-3


def test_eviction_drops_the_oldest_whole_episodes():
    replay = make_replay([9] * 5, capacity=35)  # 10 rows each: the 4th episode wraps around
    assert replay.num_episodes == 3
    kept = sorted(int(replay.states[s, 0]) for s in replay.episode_start)
    assert kept == [2, 3, 4]
    rng = np.random.default_rng(2)
    for _ in range(20):
        batch = replay.sample(8, 0.9, rng)
        assert set(batch['state'][:, 0].astype(int)) <= {2, 3, 4}
        np.testing.assert_array_equal(batch['future_state'][:, 0], batch['state'][:, 0])
    with pytest.raises(ValueError, match='exceeds the buffer capacity'):
        replay.add_episode(np.zeros((40, 2), np.float32), np.zeros((39, 2), np.float32))


@pytest.mark.parametrize('max_step', [1, 4])
def test_sample_with_steps_matches_replay_sample_and_bounds_k(max_step):
    replay = make_replay([5, 17, 50, 3, 1, 40] * 10)
    plain = replay.sample(128, 0.95, np.random.default_rng(3))
    batch = sample_with_steps(replay, 128, 0.95, np.random.default_rng(3), max_step)
    for key in plain:  # the same draws as EpisodeReplay.sample
        np.testing.assert_array_equal(batch[key], plain[key])
    t, k, offset = batch['state'][:, 1], batch['mid_offset'], batch['offset']
    np.testing.assert_array_equal(batch['next_state'][:, 1], t + 1)
    np.testing.assert_array_equal(batch['mid_state'][:, 0], batch['state'][:, 0])
    np.testing.assert_array_equal(batch['mid_state'][:, 1], t + k)
    np.testing.assert_array_equal(batch['mid_action'], batch['mid_state'])  # recorded a_{t+k}
    np.testing.assert_array_equal(batch['mid_valid'], offset >= 2)
    valid = batch['mid_valid']
    assert (k[~valid] == 0).all()
    assert (k[valid] >= 1).all() and (k[valid] < offset[valid]).all()
    assert (k <= max_step).all()


def test_intermediate_step_is_uniform_below_min_of_h_and_horizon():
    replay = make_replay([60] * 40)
    rng = np.random.default_rng(4)
    ks = []
    for _ in range(300):
        batch = sample_with_steps(replay, 40, 0.99, rng, max_step=5)
        ks.append(batch['mid_offset'][batch['offset'] >= 7])  # k uniform on 1..5 here
    counts = np.bincount(np.concatenate(ks), minlength=6)[1:]
    assert chi_square_p(counts, np.full(5, 0.2)) > 1e-3
