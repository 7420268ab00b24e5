"""
Calibration of a distributional critic's time-to-goal predictions (paper Figs. 5 and 13).

Numpy in, plain Python / numpy out, and no torch at import, so that the reach forecast (a
ROS node's helper) and the experiments share one implementation: the measures (``reliability``
and its ECE, ``offset_ece``, ``log_loss``, ``brier``, ``roc_auc``, ``ece_if_calibrated``) and
the two fits that calibration maps are made of (``isotonic``, ``fit_logistic``).

Bins are 0-based as in ``training.quantities``: bin ``k < h-1`` means "reached exactly
``k+1`` steps later" and the last bin ``h-1`` is the catch-all "``h`` or more steps later".
"""
from __future__ import annotations

import math
import pathlib

import numpy as np

__all__ = ['eq6_distribution', 'reliability', 'offset_ece', 'plot_reliability',
           'geometric_prior', 'log_loss', 'brier', 'roc_auc', 'ece_if_calibrated', 'isotonic',
           'fit_logistic']


def geometric_prior(bins: int, gamma: float) -> np.ndarray:
    """
    P(H = k) under H ~ Geom(gamma) on {1, 2, ...}, the catch-all holding P(H >= h).

    These are Eq. 12's weights: (1-gamma) gamma^(k-1) for k < h and gamma^(h-1) for the
    catch-all (Eq. 10-11); they sum to one.
    """
    if int(bins) != bins or bins < 2:
        raise ValueError(f'bins must be an integer >= 2 (the last is the catch-all), got {bins}')
    _check_gamma(gamma)
    prior = (1.0 - gamma) * gamma ** np.arange(int(bins), dtype=np.float64)
    prior[-1] = gamma ** (int(bins) - 1)
    return prior


def horizon_offset_law(bins: int, gamma: float, remaining) -> np.ndarray:
    """
    P(H = k | n steps remain in the episode) under the replay's relabelling, per row.

    The replay draws the offset of a future-state goal as dt in {1..n} with P(dt) ~ gamma^dt
    (``training.replay.sample_future_offsets``); binned as Eq. 6's bins, the catch-all holding
    P(dt >= h). ``remaining`` (N,) are the n of the rows (integers >= 1). This is what the
    offset is *before* looking at the goal: Eq. 6's posterior can only be more informative
    than it if the critic's per-bin ratios carry information about the offset.
    """
    if int(bins) != bins or bins < 2:
        raise ValueError(f'bins must be an integer >= 2 (the last is the catch-all), got {bins}')
    _check_gamma(gamma)
    n = np.asarray(remaining, dtype=np.float64).ravel()
    if n.size == 0 or np.any(n < 1) or np.any(n != np.round(n)) or not np.all(np.isfinite(n)):
        raise ValueError('remaining must hold whole numbers of steps >= 1')
    h = int(bins)
    k = np.arange(1, h, dtype=np.float64)
    # P(dt = k) = gamma^k (1 - gamma) / (gamma (1 - gamma^n)) for k <= n.
    total = gamma * (1.0 - gamma ** n)
    law = np.where(k[None] <= n[:, None], gamma ** k[None] * (1.0 - gamma), 0.0) / total[:, None]
    return np.concatenate([law, np.clip(1.0 - law.sum(1, keepdims=True), 0.0, 1.0)], axis=1)


def offset_log_likelihood(distributions, true_offsets) -> float:
    """Mean log P(true bin) of (N, h) offset distributions (offsets >= h: the catch-all)."""
    dist = np.asarray(distributions, dtype=np.float64)
    offsets = np.asarray(true_offsets, dtype=np.float64).ravel()
    if dist.ndim != 2 or offsets.shape != (dist.shape[0],):
        raise ValueError(f'need (N, h) distributions and N offsets, got {dist.shape} and '
                         f'{offsets.shape}')
    true_bins = (np.minimum(offsets, dist.shape[1]) - 1).astype(np.int64)
    return float(np.mean(np.log(np.maximum(dist[np.arange(dist.shape[0]), true_bins],
                                           1e-300))))


def _check_gamma(gamma):
    if not isinstance(gamma, (int, float, np.floating)) or not 0.0 < float(gamma) < 1.0:
        raise ValueError(f'gamma must be a number in (0, 1), got {gamma!r}')


def eq6_distribution(ratios, gamma: float, prior=None) -> np.ndarray:
    """
    Eq. 6: P(H = k | s, a, g) = w_k P(k) / sum_k' w_k' P(k'), per row.

    ``ratios`` is (N, h) (or any leading shape, bins last): the critic's per-bin density
    ratios w = C / (1 - C) = exp(logit), the last bin the catch-all. The prior P(k) is the
    paper's geometric one (``geometric_prior``) unless ``prior`` gives another, (h,) or one
    row per row of ``ratios`` (e.g. ``horizon_offset_law``). Rows sum to one. A row whose
    ratios are all zero carries no information about the offset and is refused, as are negative or
    non-finite ratios.
    """
    w = np.asarray(ratios, dtype=np.float64)
    if w.ndim < 1 or w.shape[-1] < 2:
        raise ValueError(f'ratios must have shape (N, h) with h >= 2 bins, got {w.shape}')
    if not np.all(np.isfinite(w)):
        raise ValueError('ratios must be finite (pass exp(logit) of finite logits; for very '
                         'large logits normalise in log space first)')
    if np.any(w < 0):
        raise ValueError('ratios must be >= 0 (they are density ratios C / (1 - C))')
    if prior is None:
        prior = geometric_prior(w.shape[-1], gamma)
    prior = np.asarray(prior, dtype=np.float64)
    if prior.shape[-1] != w.shape[-1] or not np.all(np.isfinite(prior)) or np.any(prior < 0):
        raise ValueError(f'prior must hold {w.shape[-1]} finite probabilities >= 0 per row, '
                         f'got shape {prior.shape}')
    weighted = w * prior
    total = weighted.sum(-1, keepdims=True)
    if np.any(total <= 0):
        rows = np.argwhere(total[..., 0] <= 0)[:5].tolist()
        raise ValueError(f'ratios of rows {rows} are all zero: Eq. 6 is undefined there')
    return weighted / total


def _bin_index(values: np.ndarray, bins: int) -> np.ndarray:
    # Equal-width bins [i/b, (i+1)/b); a probability of exactly 1 goes in the last one.
    return np.minimum((values * bins).astype(np.int64), bins - 1)


def reliability(predicted, observed, bins: int = 10) -> dict:
    """
    Reliability diagram data and expected calibration error of probabilities ``predicted``.

    ``observed`` holds the outcomes (0/1 or bools), one per prediction. Predictions fall in
    ``bins`` equal-width probability bins over [0, 1]; per bin the mean prediction
    (``bin_confidence``) is set against the frequency of the outcome (``bin_frequency``);
    empty bins get NaN and count 0. ``ece`` = sum over bins of count / N * |confidence -
    frequency|.
    """
    p = np.asarray(predicted, dtype=np.float64).ravel()
    y = np.asarray(observed).ravel()
    if int(bins) != bins or bins < 1:
        raise ValueError(f'bins must be a positive integer, got {bins!r}')
    bins = int(bins)
    if p.size == 0:
        raise ValueError('reliability needs at least one prediction')
    if p.shape != y.shape:
        raise ValueError(f'predicted has {p.size} values but observed has {y.size}')
    if not np.all(np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError('predicted must be probabilities in [0, 1]')
    if y.dtype != bool:
        y = y.astype(np.float64)
        if not np.all((y == 0) | (y == 1)):
            raise ValueError('observed must hold 0/1 outcomes (or bools)')
    y = y.astype(np.float64)
    index = _bin_index(p, bins)
    count = np.bincount(index, minlength=bins).astype(np.int64)
    sum_p = np.bincount(index, weights=p, minlength=bins)
    sum_y = np.bincount(index, weights=y, minlength=bins)
    with np.errstate(invalid='ignore', divide='ignore'):
        confidence = np.where(count > 0, sum_p / np.maximum(count, 1), np.nan)
        frequency = np.where(count > 0, sum_y / np.maximum(count, 1), np.nan)
    gaps = np.where(count > 0, np.abs(confidence - frequency), 0.0)
    ece = float((count * gaps).sum() / count.sum())
    return {'ece': ece,
            'bin_edges': np.linspace(0.0, 1.0, bins + 1),
            'bin_confidence': confidence,
            'bin_frequency': frequency,
            'bin_count': count}


def _outcomes(predicted, observed, name='predicted'):
    p = np.asarray(predicted, dtype=np.float64).ravel()
    y = np.asarray(observed).ravel().astype(np.float64)
    if p.size == 0 or p.shape != y.shape:
        raise ValueError(f'{name} has {p.size} values but observed has {y.size} (>= 1 each)')
    if not np.all((y == 0) | (y == 1)):
        raise ValueError('observed must hold 0/1 outcomes (or bools)')
    if not np.all(np.isfinite(p)):
        raise ValueError(f'{name} must be finite')
    return p, y


def log_loss(predicted, observed, eps: float = 1e-6) -> float:
    """Mean negative log likelihood of 0/1 outcomes under probabilities clipped to [eps, 1-eps]."""
    p, y = _outcomes(predicted, observed)
    p = np.clip(p, eps, 1.0 - eps)
    return float(-np.mean(y * np.log(p) + (1.0 - y) * np.log1p(-p)))


def brier(predicted, observed) -> float:
    """Mean squared difference of probabilities and 0/1 outcomes."""
    p, y = _outcomes(predicted, observed)
    return float(np.mean((p - y) ** 2))


def roc_auc(scores, observed) -> float:
    """
    Area under the ROC curve: P(score of a positive > score of a negative), ties counting half.

    Any real scores (probabilities or not); NaN when only one class is present.
    """
    s, y = _outcomes(scores, observed, 'scores')
    positives = int(y.sum())
    negatives = y.size - positives
    if positives == 0 or negatives == 0:
        return float('nan')
    order = np.argsort(s, kind='stable')
    ranks = np.empty(s.size)
    ranks[order] = np.arange(1, s.size + 1)
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    ranks = (np.bincount(inverse, weights=ranks) / counts)[inverse]  # ties: average rank
    return float((ranks[y == 1].sum() - positives * (positives + 1) / 2)
                 / (positives * negatives))


def ece_if_calibrated(predicted, bins: int = 10, draws: int = 200, seed: int = 0) -> float:
    """
    Return the ECE that perfectly calibrated probabilities ``predicted`` show on average.

    Outcomes drawn as Bernoulli(predicted), ``draws`` times: the sampling floor of
    ``reliability``'s ECE for this many predictions spread like these (a few hundred goals
    give an ECE of a few hundredths by chance alone).
    """
    p = np.asarray(predicted, dtype=np.float64).ravel()
    rng = np.random.default_rng(seed)
    return float(np.mean([reliability(p, rng.random(p.size) < p, bins)['ece']
                          for _ in range(int(draws))]))


def isotonic(x, y, weights=None, prior: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """
    Non-decreasing fit of 0/1 (or fractional) ``y`` on ``x``: knots (x, rate) of the blocks.

    Pool-adjacent-violators over the pairs sorted by ``x``; each pooled block gives one knot
    at its (weighted) mean ``x`` with its rate shrunk by ``prior`` pseudo-counts (``prior``/2
    successes and failures), so that a small block of only successes (or failures) does not
    claim exactly 1 (or 0). Evaluate with ``np.interp(x, *knots)`` (flat beyond the ends).
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    w = np.ones_like(x) if weights is None else np.asarray(weights, np.float64).ravel()
    if x.size < 1 or x.shape != y.shape or w.shape != x.shape:
        raise ValueError(f'isotonic needs as many x, y (and weights) values, >= 1 '
                         f'(got {x.size}, {y.size}, {w.size})')
    if not (np.all(np.isfinite(x)) and np.all((y >= 0) & (y <= 1)) and np.all(w > 0)):
        raise ValueError('isotonic needs finite x, outcomes in [0, 1] and positive weights')
    order = np.argsort(x, kind='stable')
    blocks = []  # [sum_wy, sum_w, sum_wx]
    for xi, yi, wi in zip(x[order], y[order], w[order]):
        blocks.append([wi * yi, wi, wi * xi])
        # Pool while the previous block's rate is not below this one's.
        while len(blocks) > 1 and (blocks[-2][0] * blocks[-1][1]
                                   >= blocks[-1][0] * blocks[-2][1]):
            s, n, sx = blocks.pop()
            blocks[-1][0] += s
            blocks[-1][1] += n
            blocks[-1][2] += sx
    knots_x = np.array([sx / n for _, n, sx in blocks])
    knots_y = np.array([(s + prior / 2) / (n + prior) for s, n, _ in blocks])
    return knots_x, np.maximum.accumulate(knots_y)  # shrinkage can break ties' order


def fit_logistic(X, y, l2: float = 1e-3, signs=None, weights=None,
                 iterations: int = 100) -> tuple[np.ndarray, float]:
    """
    Ridge-regularised logistic regression P(y = 1) = sigmoid(X w + b), sign-constrained.

    ``X`` (N, F) should be standardised (the penalty ``l2`` x N x |w|^2 / 2 treats the
    columns alike; the intercept is not penalised). ``signs`` (F,) of +1 / -1 / 0 asks for
    w_f >= 0 / <= 0 / either: a coefficient that comes out with the wrong sign is fixed at 0
    and the rest refitted (an active set), so the fit is monotone in those features. Newton's
    method; returns (w, b).
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).ravel()
    if X.ndim != 2 or X.shape[0] != y.size or y.size < 1:
        raise ValueError(f'fit_logistic needs X (N, F) and N outcomes, got {X.shape} and '
                         f'{y.size}')
    if not (np.all(np.isfinite(X)) and np.all((y >= 0) & (y <= 1))):
        raise ValueError('fit_logistic needs finite features and outcomes in [0, 1]')
    n, f = X.shape
    w8 = np.ones(n) if weights is None else np.asarray(weights, np.float64).ravel()
    signs = np.zeros(f) if signs is None else np.asarray(signs, np.float64).ravel()
    if signs.shape != (f,) or not np.all(np.isin(signs, (-1, 0, 1))):
        raise ValueError(f'signs must hold {f} values of -1, 0 or +1')
    if l2 <= 0:
        raise ValueError('l2 must be > 0 (the fit is regularised)')
    active = np.ones(f, dtype=bool)
    while True:
        Z = np.c_[np.ones(n), X[:, active]]
        penalty = l2 * w8.sum() * np.eye(Z.shape[1])
        penalty[0, 0] = 1e-9 * w8.sum()  # the intercept: only enough to keep H invertible
        theta = np.zeros(Z.shape[1])
        for _ in range(iterations):
            p = 1.0 / (1.0 + np.exp(-np.clip(Z @ theta, -50, 50)))
            grad = Z.T @ (w8 * (p - y)) + penalty @ theta
            hess = (Z * (w8 * p * (1 - p))[:, None]).T @ Z + penalty
            step = np.linalg.solve(hess, grad)
            theta -= step
            if np.max(np.abs(step)) < 1e-10:
                break
        coef = np.zeros(f)
        coef[active] = theta[1:]
        wrong = active & (coef * signs < 0)
        if not wrong.any():
            return coef, float(theta[0])
        active &= ~wrong


def offset_ece(distributions, true_offsets, bins: int = 10) -> dict:
    """
    Calibration of predicted offset distributions against the offsets that happened.

    ``distributions`` is (N, h): per row P(H = k+1) for bins k < h-1 and the catch-all
    P(H >= h) last (e.g. ``eq6_distribution``). ``true_offsets`` (N,) are the observed
    offsets in steps (integers >= 1; anything >= h, including ``inf`` for a goal never
    reached, is the catch-all). For each k = 1 .. h-1 the predicted P(H <= k) is set against
    the observed frequency of (offset <= k) over ``bins`` equal-width probability bins; the
    ECE is the mean over k of the per-k ECE.

    Returns ``ece``, ``per_k`` (k, ECE per k), ``per_k_reliability`` (the ``reliability``
    dict per k), ``pooled`` (``reliability`` over all (row, k) pairs, for one diagram),
    ``confusion`` ((h, h) counts: row = true bin, column = argmax of the prediction) and
    ``count`` (N).
    """
    dist = np.asarray(distributions, dtype=np.float64)
    if dist.ndim != 2 or dist.shape[1] < 2:
        raise ValueError(f'distributions must have shape (N, h) with h >= 2, got {dist.shape}')
    n, h = dist.shape
    if n == 0:
        raise ValueError('offset_ece needs at least one row')
    if not np.all(np.isfinite(dist)) or np.any(dist < 0):
        raise ValueError('distributions must be finite and >= 0')
    if not np.allclose(dist.sum(1), 1.0, atol=1e-4):
        bad = np.argwhere(~np.isclose(dist.sum(1), 1.0, atol=1e-4)).ravel()[:5].tolist()
        raise ValueError(f'rows {bad} of distributions do not sum to 1 (normalise with Eq. 6)')
    offsets = np.asarray(true_offsets, dtype=np.float64).ravel()
    if offsets.shape != (n,):
        raise ValueError(f'true_offsets has {offsets.size} values for {n} distributions')
    if np.any(np.isnan(offsets)) or np.any(offsets < 1):
        raise ValueError('true_offsets must be offsets in steps >= 1 (inf for never reached)')
    finite = np.isfinite(offsets)
    if np.any(offsets[finite] != np.round(offsets[finite])):
        raise ValueError('true_offsets must be whole numbers of steps')
    true_bins = (np.minimum(offsets, h) - 1).astype(np.int64)
    cumulative = np.clip(np.cumsum(dist, axis=1), 0.0, 1.0)
    per_k, per_k_rel, all_p, all_y = [], [], [], []
    for k in range(1, h):
        predicted, observed = cumulative[:, k - 1], offsets <= k
        result = reliability(predicted, observed, bins)
        per_k.append((k, result['ece']))
        per_k_rel.append(result)
        all_p.append(predicted)
        all_y.append(observed)
    confusion = np.zeros((h, h), dtype=np.int64)
    np.add.at(confusion, (true_bins, dist.argmax(1)), 1)
    return {'ece': float(np.mean([e for _, e in per_k])),
            'per_k': per_k,
            'per_k_reliability': per_k_rel,
            'pooled': reliability(np.concatenate(all_p), np.concatenate(all_y), bins),
            'confusion': confusion,
            'count': int(n)}


def plot_reliability(result: dict, path, title: str = '') -> None:
    """
    Write a reliability diagram (PNG) of ``reliability`` or ``offset_ece`` output to ``path``.

    For ``offset_ece`` output the pooled (row, k) pairs are drawn, with the mean per-k ECE in
    the legend, beside the confusion matrix.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    if 'pooled' in result:
        rel, ece, confusion = result['pooled'], result['ece'], result.get('confusion')
    elif 'bin_confidence' in result:
        rel, ece, confusion = result, result['ece'], None
    else:
        raise ValueError('plot_reliability needs the dict of reliability() or offset_ece()')
    columns = 2 if confusion is not None else 1
    fig, axes = plt.subplots(1, columns, figsize=(5 * columns, 4.5), squeeze=False)
    ax = axes[0, 0]
    edges = np.asarray(rel['bin_edges'])
    centres = (edges[:-1] + edges[1:]) / 2
    frequency = np.nan_to_num(np.asarray(rel['bin_frequency'], dtype=float))
    ax.bar(centres, frequency, width=np.diff(edges), edgecolor='k', alpha=0.7,
           label=f'observed (ECE {ece:.3f})')
    confidence = np.asarray(rel['bin_confidence'], dtype=float)
    shown = np.isfinite(confidence)
    ax.plot(confidence[shown], frequency[shown], 'o', color='C3', label='mean prediction')
    ax.plot([0, 1], [0, 1], '--', color='gray', label='perfect calibration')
    ax.set_xlabel('predicted probability')
    ax.set_ylabel('observed frequency')
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc='upper left', fontsize=8)
    ax.set_title(title or 'reliability')
    if confusion is not None:
        ax = axes[0, 1]
        confusion = np.asarray(confusion, dtype=float)
        rows = confusion.sum(1, keepdims=True)
        with np.errstate(invalid='ignore', divide='ignore'):
            shares = np.where(rows > 0, confusion / np.maximum(rows, 1), math.nan)
        image = ax.imshow(shares, origin='lower', cmap='viridis', vmin=0, vmax=1)
        ax.set_xlabel('predicted bin (argmax of Eq. 6), last = catch-all')
        ax.set_ylabel('true offset bin')
        ax.set_title('confusion (row-normalised)')
        fig.colorbar(image, ax=ax, fraction=0.046)
    fig.tight_layout()
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(path), dpi=100)
    plt.close(fig)
