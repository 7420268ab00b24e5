"""
Verdicts computed from the numbers: one rule for every claim of docs/EXPERIMENTS.md.

The rule (stated at the top of EXPERIMENTS.md under "Verdict rule", and tested here):

- "not run": a side has no seed;
- "not shown": neither side left the random floor (each side's Wilson 95 % interval of its
  success over all episodes reaches down to the floor);
- "reproduced": the paper's direction, with the 95 % CI of the difference excluding 0 (for a
  claim of equality: the CI inside +-0.1 success), at a budget where both curves have levelled
  off (each seed's last three evaluations within 0.05);
- "contradicted": the CI excludes 0 the other way (for equality: excludes 0 at all), at such a
  budget;
- "partial": anything else (the paper's direction but not significant, or not levelled off).

The seed is the unit of the comparison: the difference of the two sides' mean success over
seeds, its CI by a bootstrap over seeds (resampled within each side), and a two-sided
permutation test of the seed means.
"""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

EQUALITY_MARGIN = 0.1   # a claim of equality holds when the CI lies inside +-0.1 success
LEVEL_TOLERANCE = 0.05  # a curve has levelled off when its last three evals are this close
Z95 = 1.959963984540054


@dataclasses.dataclass(frozen=True)
class Claim:
    """
    A claim of the paper comparing two algorithms on one measure.

    The paper says ``a``'s ``measure`` is above (``greater``), below (``less``) or about the
    same as (``equal``) ``b``'s: success by default; Fig. 8's losses and gradient norms name
    theirs. A measure other than success has no floor, and no curve known to have levelled
    off, so its verdict is at most "partial" unless its sides record the last evaluations.
    """

    a: str
    b: str
    relation: str        # 'greater' | 'less' | 'equal'
    text: str = ''
    measure: str = 'success'
    # The task panels the claim is about; () for every panel that has both sides (the paper's
    # "all but the easiest tasks" is two claims: 'greater' on the others, 'equal' on those).
    tasks: tuple[str, ...] = ()

    def applies_to(self, task: str) -> bool:
        return not self.tasks or task in self.tasks

    def __post_init__(self):
        if self.relation not in ('greater', 'less', 'equal'):
            raise ValueError(f"a claim's relation is 'greater', 'less' or 'equal', got "
                             f'{self.relation!r}')


@dataclasses.dataclass(frozen=True)
class Side:
    """
    One algorithm's seeds in a cell.

    Final success rates (or the claim's measure, one value per seed), episodes each, and the
    last evaluations.
    """

    success: tuple[float, ...]
    episodes: tuple[int, ...]
    last_evals: tuple[tuple[float, ...], ...] = ()   # per seed; () when not recorded

    @property
    def successes(self) -> int:
        return int(round(sum(s * n for s, n in zip(self.success, self.episodes))))

    @property
    def levelled(self) -> bool:
        """Every seed's last three evaluations within LEVEL_TOLERANCE (unknown: False)."""
        if len(self.last_evals) != len(self.success) or not self.success:
            return False
        return all(len(e) >= 3 and max(e[-3:]) - min(e[-3:]) <= LEVEL_TOLERANCE + 1e-12
                   for e in self.last_evals)


def wilson(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate; (nan, nan) without trials."""
    if trials <= 0:
        return math.nan, math.nan
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) \
        / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_difference(a, b, draws: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile CI of mean(a) - mean(b), resampling seeds within each side."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    rng = np.random.default_rng(seed)
    means_a = a[rng.integers(0, a.size, (draws, a.size))].mean(1)
    means_b = b[rng.integers(0, b.size, (draws, b.size))].mean(1)
    low, high = np.percentile(means_a - means_b, [2.5, 97.5])
    return float(low), float(high)


def permutation_p(a, b, exact_limit: int = 20_000, draws: int = 20_000, seed: int = 0) -> float:
    """Two-sided permutation test of mean(a) = mean(b) over the seeds (exact when few)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    pooled, n = np.r_[a, b], a.size
    observed = abs(a.mean() - b.mean())
    if math.comb(pooled.size, n) <= exact_limit:
        splits = (np.array(c) for c in itertools.combinations(range(pooled.size), n))
        stats = [abs(pooled[c].mean() - np.delete(pooled, c).mean()) for c in splits]
    else:
        rng = np.random.default_rng(seed)
        stats = []
        for _ in range(draws):
            order = rng.permutation(pooled.size)
            stats.append(abs(pooled[order[:n]].mean() - pooled[order[n:]].mean()))
    stats = np.asarray(stats)
    return float(np.mean(stats >= observed - 1e-12))


def compare(claim: Claim, a: Side, b: Side, floor: float) -> dict:
    """Return the verdict of ``claim`` and the numbers it follows from."""
    out = {'claim': claim.text or f'{claim.a} {claim.relation} {claim.b}', 'a': claim.a,
           'b': claim.b, 'relation': claim.relation, 'seeds_a': len(a.success),
           'seeds_b': len(b.success), 'floor': floor}
    if not a.success or not b.success:
        return {**out, 'verdict': 'not run'}
    rate = claim.measure == 'success'
    for name, side in (('a', a), ('b', b)):
        if rate:
            trials = sum(side.episodes)
            out[f'success_{name}'] = side.successes / trials
            out[f'wilson_{name}'] = wilson(side.successes, trials)
        out[f'levelled_{name}'] = side.levelled
    out['difference'] = float(np.mean(a.success) - np.mean(b.success))
    low, high = bootstrap_difference(a.success, b.success)
    out['difference_ci'] = (low, high)
    out['p_permutation'] = permutation_p(a.success, b.success)
    if rate and out['wilson_a'][0] <= floor and out['wilson_b'][0] <= floor:
        return {**out, 'verdict': 'not shown'}
    levelled = out['levelled_a'] and out['levelled_b']
    if claim.relation == 'greater':
        right, wrong = low > 0, high < 0
    elif claim.relation == 'less':
        right, wrong = high < 0, low > 0
    else:
        right, wrong = -EQUALITY_MARGIN < low and high < EQUALITY_MARGIN, low > 0 or high < 0
    if levelled and right:
        verdict = 'reproduced'
    elif levelled and wrong:
        verdict = 'contradicted'
    else:
        verdict = 'partial'
    return {**out, 'verdict': verdict}


@dataclasses.dataclass(frozen=True)
class ValueClaim:
    """
    The paper says a measured quantity ``measure`` of ``algo`` is above zero (``greater``).

    Prop. 2: the MC distance's triangle gap d(1,6) - d(1,2) - d(2,6) > 0. ``exact`` names the
    measure that holds the quantity's Bayes-optimal value for each run ('' when unknown).
    """

    algo: str
    measure: str
    exact: str = ''
    text: str = ''


def compare_value(claim: ValueClaim, values, exact=None) -> dict:
    """
    Judge a ValueClaim by the rule of a difference, with zero as the other side.

    The CI is a bootstrap of the mean over seeds (the unit). In place of "levelled off", the
    budget condition of an estimator with a known Bayes optimum: the exact value lies inside
    that CI (the estimate has reached its target). "reproduced": the CI above 0 at such a
    budget; "contradicted": below 0 at such a budget; "partial" otherwise; "not run": no seed.
    """
    values = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    out = {'claim': claim.text or f'{claim.algo} {claim.measure} > 0', 'a': claim.algo,
           'b': '0', 'relation': 'greater', 'seeds_a': len(values)}
    if not values:
        return {**out, 'verdict': 'not run'}
    low, high = bootstrap_difference(values, [0.0])
    out.update({'difference': float(np.mean(values)), 'difference_ci': (low, high)})
    converged = exact is not None and low <= float(exact) <= high
    out['levelled_a'] = converged
    if converged and low > 0:
        verdict = 'reproduced'
    elif converged and high < 0:
        verdict = 'contradicted'
    else:
        verdict = 'partial'
    return {**out, 'verdict': verdict}


COST_TOLERANCE = 0.1    # a cost claim holds when the measured ratio is within 10 % of it


def compare_cost(claim: str, paper_ratio: float, measured_ratio: float) -> dict:
    """
    Judge a cost claim ("+6.5 % parameters", "negligible effect on speed": a ratio of 1).

    Deterministic counts and side-by-side timings have no seeds to resample, so the rule is
    a tolerance: "reproduced" when the measured ratio is within ``COST_TOLERANCE`` of the
    paper's (relative), "contradicted" otherwise.
    """
    if not (paper_ratio > 0 and math.isfinite(measured_ratio) and measured_ratio > 0):
        return {'claim': claim, 'paper_ratio': paper_ratio, 'measured_ratio': measured_ratio,
                'verdict': 'not run'}
    off = measured_ratio / paper_ratio - 1.0
    return {'claim': claim, 'paper_ratio': paper_ratio, 'measured_ratio': measured_ratio,
            'relative_difference': off,
            'verdict': 'reproduced' if abs(off) <= COST_TOLERANCE else 'contradicted'}
