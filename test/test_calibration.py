"""Calibration measures of training.calibration against hand-computed values."""
import subprocess
import sys

import numpy as np
import pytest

from training import calibration


def test_eq6_weights_bins_by_the_geometric_prior_with_the_catch_all_last():
    # gamma = 0.5, h = 3: prior (1-g), (1-g) g, g^2 = 0.5, 0.25, 0.25.
    assert calibration.geometric_prior(3, 0.5) == pytest.approx([0.5, 0.25, 0.25])
    dist = calibration.eq6_distribution([[1.0, 1.0, 1.0], [2.0, 0.0, 1.0]], 0.5)
    # Row 2: weighted 1, 0, 0.25 -> 0.8, 0, 0.2.
    np.testing.assert_allclose(dist, [[0.5, 0.25, 0.25], [0.8, 0.0, 0.2]])
    # Any leading shape, rows sum to one, a per-row factor changes nothing.
    ratios = np.random.default_rng(0).random((4, 5, 21)) + 0.01
    out = calibration.eq6_distribution(ratios, 0.99)
    np.testing.assert_allclose(out.sum(-1), 1.0)
    np.testing.assert_allclose(calibration.eq6_distribution(ratios * 7.0, 0.99), out)


def test_the_horizon_law_by_hand_and_against_the_replays_own_draws():
    # gamma = 0.5, 3 steps left, h = 3: P(dt) ~ 0.5, 0.25, 0.125 -> 4/7, 2/7, 1/7 (dt = 3 is
    # the catch-all); 1 step left: dt = 1 surely.
    law = calibration.horizon_offset_law(3, 0.5, [3, 1])
    np.testing.assert_allclose(law, [[4 / 7, 2 / 7, 1 / 7], [1.0, 0.0, 0.0]])
    # What training.replay draws, binned, against the law (4 standard errors per bin).
    from training.replay import sample_future_offsets
    remaining = np.repeat([2, 7, 20, 50], 20000)
    dt = sample_future_offsets(remaining, 0.9, np.random.default_rng(3))
    law = calibration.horizon_offset_law(11, 0.9, remaining)
    for n in (2, 7, 20, 50):
        rows = remaining == n
        seen = np.bincount(np.minimum(dt[rows], 11) - 1, minlength=11) / rows.sum()
        p = law[rows][0]
        assert np.all(np.abs(seen - p) <= 4 * np.sqrt(p * (1 - p) / rows.sum()) + 1e-12), n
    # Equal ratios leave Eq. 6 at the prior it is given; the likelihood by hand.
    prior = calibration.horizon_offset_law(3, 0.5, [3, 3])
    np.testing.assert_allclose(calibration.eq6_distribution(np.ones((2, 3)), 0.5, prior), prior)
    assert calibration.offset_log_likelihood(prior, [1, 5]) == pytest.approx(
        (np.log(4 / 7) + np.log(1 / 7)) / 2)
    with pytest.raises(ValueError, match='whole numbers'):
        calibration.horizon_offset_law(3, 0.5, [0])
    with pytest.raises(ValueError, match='prior must hold 3'):
        calibration.eq6_distribution(np.ones((2, 3)), 0.5, [0.5, 0.5])


@pytest.mark.parametrize('ratios, gamma, match', [
    ([[1.0, -1.0]], 0.9, '>= 0'),
    ([[1.0, np.nan]], 0.9, 'finite'),
    ([[0.0, 0.0], [1.0, 1.0]], 0.9, r'rows \[\[0\]\] are all zero'),
    ([[1.0]], 0.9, 'h >= 2'),
    ([[1.0, 1.0]], 1.0, 'gamma'),
])
def test_eq6_refuses_bad_input(ratios, gamma, match):
    with pytest.raises(ValueError, match=match):
        calibration.eq6_distribution(ratios, gamma)


def test_reliability_by_hand():
    result = calibration.reliability([0.05, 0.15, 0.95, 1.0], [0, 1, 1, 1])
    # Bins 0, 1 and 9 (1.0 goes in the last bin): gaps 0.05, 0.85 and |0.975 - 1| twice.
    assert result['ece'] == pytest.approx((0.05 + 0.85 + 2 * 0.025) / 4)
    assert result['bin_count'].tolist() == [1, 1, 0, 0, 0, 0, 0, 0, 0, 2]
    assert result['bin_confidence'][9] == pytest.approx(0.975)
    assert result['bin_frequency'][1] == 1.0
    assert np.isnan(result['bin_confidence'][4])
    np.testing.assert_allclose(result['bin_edges'], np.linspace(0, 1, 11))


@pytest.mark.parametrize('predicted, observed, match', [
    ([0.5, 1.2], [0, 1], r'\[0, 1\]'),
    ([0.5], [0, 1], 'observed has 2'),
    ([0.5], [2], '0/1'),
    ([], [], 'at least one'),
])
def test_reliability_refuses_bad_input(predicted, observed, match):
    with pytest.raises(ValueError, match=match):
        calibration.reliability(predicted, observed)


def test_offset_ece_by_hand():
    dist = [[0.5, 0.3, 0.2], [0.1, 0.1, 0.8]]
    # Offsets 1 and 5 (5 >= h = 3 is the catch-all).
    result = calibration.offset_ece(dist, [1, 5])
    # k = 1: P(H<=1) = 0.5, 0.1 against 1, 0 -> gaps 0.5, 0.1 -> 0.3.
    # k = 2: P(H<=2) = 0.8, 0.2 against 1, 0 -> gaps 0.2, 0.2 -> 0.2.
    assert [k for k, _ in result['per_k']] == [1, 2]
    assert [e for _, e in result['per_k']] == pytest.approx([0.3, 0.2])
    assert result['ece'] == pytest.approx(0.25)
    assert result['confusion'].tolist() == [[1, 0, 0], [0, 0, 0], [0, 0, 1]]
    assert result['pooled']['bin_count'].sum() == 4
    # A goal never reached (inf) is the catch-all, as is any offset >= h.
    same = calibration.offset_ece(dist, [1, np.inf])
    assert same['ece'] == pytest.approx(0.25)


@pytest.mark.parametrize('dist, offsets, match', [
    ([[0.5, 0.4]], [1], 'sum to 1'),
    ([[0.5, 0.5]], [0], '>= 1'),
    ([[0.5, 0.5]], [1.5], 'whole'),
    ([[0.5, 0.5]], [1, 2], '2 values for 1'),
    ([0.5, 0.5], [1], r'\(N, h\)'),
])
def test_offset_ece_refuses_bad_input(dist, offsets, match):
    with pytest.raises(ValueError, match=match):
        calibration.offset_ece(dist, offsets)


def test_plot_reliability_writes_png_for_both_results(tmp_path):
    dist = calibration.eq6_distribution(np.random.default_rng(1).random((50, 6)) + 0.1, 0.9)
    offsets = np.random.default_rng(2).integers(1, 9, 50)
    for name, result in (('a.png', calibration.offset_ece(dist, offsets)),
                         ('sub/b.png', calibration.reliability([0.2, 0.7], [0, 1]))):
        calibration.plot_reliability(result, tmp_path / name, 'title')
        assert (tmp_path / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    with pytest.raises(ValueError, match='reliability'):
        calibration.plot_reliability({'x': 1}, tmp_path / 'c.png', '')


def test_calibration_imports_no_torch():
    code = 'import sys, training.calibration; print("torch" in sys.modules)'
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == 'False'


def test_proper_scores_and_auc_by_hand():
    assert calibration.log_loss([0.8, 0.25], [1, 0]) == pytest.approx(
        -(np.log(0.8) + np.log(0.75)) / 2)
    assert calibration.log_loss([1.0], [0]) == pytest.approx(-np.log(1e-6))  # clipped
    assert calibration.brier([0.8, 0.25], [1, 0]) == pytest.approx((0.04 + 0.0625) / 2)
    # Pairs (pos, neg): (0.9, 0.1) yes, (0.9, 0.5) yes, (0.5, 0.1) yes, (0.5, 0.5) half.
    assert calibration.roc_auc([0.9, 0.5, 0.5, 0.1], [1, 1, 0, 0]) == pytest.approx(3.5 / 4)
    assert calibration.roc_auc([-3.0, 7.0], [0, 1]) == 1.0  # any real scores
    assert np.isnan(calibration.roc_auc([0.2, 0.3], [1, 1]))
    with pytest.raises(ValueError, match='0/1'):
        calibration.brier([0.5], [0.5])
    # Calibrated predictions of a few hundred outcomes: an ECE of a few hundredths by chance.
    floor = calibration.ece_if_calibrated(np.full(200, 0.5))
    assert 0.02 < floor < 0.08
    assert calibration.ece_if_calibrated(np.full(20000, 0.5)) < 0.01


def test_isotonic_pools_violators_and_shrinks_blocks():
    # Sorted by x: 0, 1, 0, 1 -> blocks [0], [1, 0] pooled to 0.5, [1].
    x, p = calibration.isotonic([1.0, 2.0, 3.0, 4.0], [0, 1, 0, 1], prior=0.0)
    np.testing.assert_allclose(x, [1.0, 2.5, 4.0])
    np.testing.assert_allclose(p, [0.0, 0.5, 1.0])
    _, p = calibration.isotonic([1.0, 2.0], [1, 1], prior=1.0)  # (2 + 0.5) / 3
    np.testing.assert_allclose(p, [2.5 / 3])
    # Weights count as repeated rows.
    x, p = calibration.isotonic([0.0, 1.0], [1, 0], weights=[3, 1], prior=0.0)
    np.testing.assert_allclose((x, p), ([0.25], [0.75]))
    with pytest.raises(ValueError, match='outcomes in'):
        calibration.isotonic([0.0], [2.0])


def test_fit_logistic_recovers_known_coefficients_and_keeps_signs():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(40000, 3))
    truth = np.array([1.2, -0.7, 0.0])
    y = rng.random(40000) < 1 / (1 + np.exp(-(X @ truth + 0.4)))
    w, b = calibration.fit_logistic(X, y, l2=1e-6)
    np.testing.assert_allclose(w, truth, atol=0.05)
    assert b == pytest.approx(0.4, abs=0.05)
    # Ridge shrinks; asking the second coefficient to be >= 0 fixes it at 0 (not negative).
    shrunk, _ = calibration.fit_logistic(X, y, l2=0.1)
    assert np.all(np.abs(shrunk[:2]) < np.abs(w[:2]))
    w, _ = calibration.fit_logistic(X, y, l2=1e-6, signs=[1, 1, 0])
    assert w[1] == 0.0 and w[0] > 0.9
    with pytest.raises(ValueError, match='signs'):
        calibration.fit_logistic(X, y, signs=[1, 2, 0])
    with pytest.raises(ValueError, match='l2'):
        calibration.fit_logistic(X, y, l2=0.0)
