"""The verdict rule of docs/EXPERIMENTS.md, fed synthetic results with known answers."""
import math

import pytest

from training.experiments.verdicts import (Claim, Side, bootstrap_difference, compare,
                                           permutation_p, wilson)

FLAT = ((0.8, 0.82, 0.81),)


def side(rates, episodes=50, levelled=True):
    evals = tuple((r, r + 0.01, r) if levelled else (r - 0.3, r - 0.1, r) for r in rates)
    return Side(tuple(rates), (episodes,) * len(rates), evals)


def test_wilson_matches_hand_values_and_stays_inside_0_1():
    assert wilson(5, 5)[0] == pytest.approx(0.5655, abs=1e-4) and wilson(5, 5)[1] == 1.0
    assert wilson(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    low, high = wilson(12, 15)
    assert (low, high) == (pytest.approx(0.5481, abs=1e-4), pytest.approx(0.9295, abs=1e-4))
    assert all(math.isnan(v) for v in wilson(0, 0))


def test_the_seed_is_the_unit_of_the_difference():
    low, high = bootstrap_difference([0.9, 0.95, 1.0, 0.9, 0.95], [0.1, 0.2, 0.1, 0.15, 0.2])
    assert 0.6 < low < high < 0.9
    assert permutation_p([0.9, 0.95, 1.0, 0.9, 0.95], [0.1, 0.2, 0.1, 0.15, 0.2]) \
        == pytest.approx(2 / 252)   # the two extreme splits of 10 choose 5
    assert permutation_p([0.5, 0.6], [0.6, 0.5]) == 1.0


@pytest.mark.parametrize('claim, a, b, verdict', [
    (Claim('dnce', 'mc', 'greater'), side([0.9, 0.95, 1.0, 0.9, 0.95]),
     side([0.1, 0.2, 0.1, 0.15, 0.2]), 'reproduced'),
    (Claim('dnce', 'mc', 'greater'), side([0.1, 0.2, 0.1, 0.15, 0.2]),
     side([0.9, 0.95, 1.0, 0.9, 0.95]), 'contradicted'),
    # The paper's direction, not significant.
    (Claim('dnce', 'mc', 'greater'), side([0.6, 0.2, 0.9, 0.4, 0.5]),
     side([0.5, 0.3, 0.6, 0.1, 0.4]), 'partial'),
    # Significant, but the curves still rise: not levelled off.
    (Claim('dnce', 'mc', 'greater'), side([0.9, 0.95, 1.0, 0.9, 0.95], levelled=False),
     side([0.1, 0.2, 0.1, 0.15, 0.2]), 'partial'),
    (Claim('dnce', 'cnce', 'equal'), side([0.95, 0.97, 0.96, 0.98, 0.95]),
     side([0.96, 0.95, 0.97, 0.96, 0.97]), 'reproduced'),
    (Claim('dnce', 'cnce', 'equal'), side([0.95, 0.97, 0.96, 0.98, 0.95]),
     side([0.5, 0.55, 0.6, 0.5, 0.45]), 'contradicted'),
    # Equal in mean but too noisy to bound the difference within 0.1.
    (Claim('dnce', 'cnce', 'equal'), side([0.2, 0.9, 0.5, 0.8, 0.3]),
     side([0.9, 0.2, 0.6, 0.3, 0.7]), 'partial'),
    (Claim('dnce', 'mc', 'greater'), side([0.02, 0.0, 0.04]), side([0.0, 0.02, 0.0]),
     'not shown'),
    (Claim('dnce', 'mc', 'greater'), side([0.9]), Side((), ()), 'not run'),
])
def test_each_verdict_follows_from_the_numbers(claim, a, b, verdict):
    result = compare(claim, a, b, floor=0.02)
    assert result['verdict'] == verdict, result


def test_unknown_curves_are_never_levelled_and_a_bad_relation_is_refused():
    assert not Side((0.9,), (50,)).levelled
    with pytest.raises(ValueError, match="'greater', 'less' or 'equal'"):
        Claim('a', 'b', 'better')


def test_a_cost_claim_holds_within_ten_percent_of_the_paper_ratio():
    from training.experiments.verdicts import compare_cost
    assert compare_cost('params', 1.065, 1.10)['verdict'] == 'reproduced'
    assert compare_cost('params', 1.065, 1.20)['verdict'] == 'contradicted'
    assert compare_cost('speed', 1.0, 0.95)['verdict'] == 'reproduced'
    slower = compare_cost('speed', 1.0, 3.0)
    assert slower['verdict'] == 'contradicted' and slower['relative_difference'] == 2.0
    assert compare_cost('speed', 1.0, float('nan'))['verdict'] == 'not run'


def test_a_value_claim_needs_its_bayes_optimum_inside_the_ci_to_be_judged():
    from training.experiments.verdicts import ValueClaim, compare_value
    claim = ValueClaim('mc_regression', 'triangle_gap', 'triangle_gap_exact')
    above, below = [0.9, 1.0, 1.1, 0.95, 1.05], [-0.9, -1.0, -1.1, -0.95, -1.05]
    assert compare_value(claim, above, exact=1.0)['verdict'] == 'reproduced'
    assert compare_value(claim, below, exact=-1.0)['verdict'] == 'contradicted'
    # The estimate has not reached the exact value: its sign says nothing yet.
    assert compare_value(claim, below, exact=1.0)['verdict'] == 'partial'
    assert compare_value(claim, above, exact=None)['verdict'] == 'partial'
    assert compare_value(claim, [-0.5, 0.5, 0.1, -0.1, 0.0], exact=0.0)['verdict'] == 'partial'
    assert compare_value(claim, [], exact=1.0)['verdict'] == 'not run'
    low, high = compare_value(claim, above, exact=1.0)['difference_ci']
    assert 0.9 <= low < 1.0 < high <= 1.1


def test_a_claim_on_another_measure_compares_its_values_and_has_no_floor():
    lower, higher = side([-5.0, -5.2, -4.9, -5.1, -5.0]), side([0.1, 0.0, 0.2, 0.1, 0.05])
    claim = Claim('dnce', 'cnce', 'less', measure='final_actor_loss')
    assert compare(claim, lower, higher, floor=0.0)['verdict'] == 'reproduced'
    assert compare(claim, higher, lower, floor=0.0)['verdict'] == 'contradicted'
    # Values near 0 are no "floor" outside success rates.
    near_zero = side([0.001, 0.002, 0.0, 0.001, 0.002])
    assert compare(Claim('dnce', 'cnce', 'less', measure='final_critic_grad_norm'),
                   near_zero, side([0.5, 0.6, 0.55, 0.5, 0.6]), floor=0.02)['verdict'] \
        == 'reproduced'
