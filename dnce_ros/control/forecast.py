"""
The reach forecast, without ROS: when and whether the policy will reach its goal.

The distributional critic of a DNCE checkpoint gives, for (s, a, g), one logit per bin: the
log density ratio of reaching g exactly k steps after (s, a) (the last bin: h or more steps).
From it, in numpy like the actor (policy_node stays free of torch):

- Eq. 6: P(H = k | s, a, g), the offset at which g is reached, *given* that it is reached
  (no "never" mass; the catch-all means "after h-1 steps");
- the expected steps (the catch-all counted as h, so a lower bound, as Sec. 4.3), and the
  steps by which arrival is 50 % and 90 % likely given arrival (h: "h or more");
- log Q, Eq. 12: a relative reachability score, not a probability;
- P(reach): the probability that the goal is reached within an episode's length, which only
  a calibration map fitted on held-out rollouts can give (``CalibrationMap``: a monotone map
  of a linear index over the forecast's own numbers, by default log Q and the straight-line
  goal distance; a JSON file shipped beside the checkpoint:
  ``<checkpoint stem>.calibration.json``).

Eq. 6, the calibration measures and the fits are ``training.calibration``'s (numpy, no torch).
"""
from __future__ import annotations

import bisect
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from training import calibration
from training import checkpoint as ckpt

# Algorithms whose critic logits are Eq. 4's per-bin log ratios, so that Eq. 6 and 12 apply.
FORECAST_ALGOS = ('dnce', 'dnce_tc', 'dnce_tc1')
CALIBRATION_FORMAT = 'dnce_reach_calibration/2'
LEGACY_FORMAT = 'dnce_reach_calibration/1'  # knots of log Q alone: still read


class ForecastUnavailable(Exception):
    """A checkpoint that cannot give a forecast (no critic, another algorithm, bad sizes)."""


def calibration_path(checkpoint_path: str | Path) -> Path:
    """Where the calibration map of a checkpoint lives: beside it, same stem."""
    path = Path(checkpoint_path)
    return path.with_name(path.stem + '.calibration.json')


class NumpyCritic:
    """The distributional critic's forward pass (Alg. 2) in numpy (float32)."""

    def __init__(self, weights: dict[str, np.ndarray], bins: int):
        self.sa = self._mlp(weights, 'critic.sa_encoder')
        self.g = self._mlp(weights, 'critic.g_encoder')
        self.bins = int(bins)
        out = self.sa[-1][0].shape[1]
        if out % self.bins or self.g[-1][0].shape[1] != out:
            raise ForecastUnavailable(
                f'critic outputs {out} and {self.g[-1][0].shape[1]} values, not repr_dim x '
                f'{self.bins} bins')
        self.repr_dim = out // self.bins
        self.sa_in, self.g_in = self.sa[0][0].shape[0], self.g[0][0].shape[0]

    @staticmethod
    def _mlp(weights, prefix):
        layers = sorted({int(k.split('.')[2]) for k in weights if k.startswith(prefix + '.')})
        if not layers:
            raise ForecastUnavailable(f'the checkpoint holds no {prefix}.* tensors')
        return [(np.ascontiguousarray(weights[f'{prefix}.{i}.weight'].T, dtype=np.float32),
                 np.asarray(weights[f'{prefix}.{i}.bias'], dtype=np.float32)) for i in layers]

    @staticmethod
    def _run(layers, x):
        x = np.asarray(x, dtype=np.float32)
        for w, b in layers[:-1]:
            x = np.maximum(x @ w + b, 0.0)
        w, b = layers[-1]
        return x @ w + b

    def encode_goal(self, goal: np.ndarray) -> np.ndarray:
        """(N, h, repr_dim) goal representations; a goal is fixed, so this is done once."""
        return self._run(self.g, np.atleast_2d(goal)).reshape(-1, self.bins, self.repr_dim)

    def logits(self, state, action, goal_repr: np.ndarray) -> np.ndarray:
        """(N, h) logits of (state, action) rows against goal representations (N or 1 rows)."""
        sa = np.concatenate([np.atleast_2d(state), np.atleast_2d(action)], axis=-1)
        sa_repr = self._run(self.sa, sa).reshape(-1, self.bins, self.repr_dim)
        return (sa_repr * goal_repr).sum(-1)

    def fold_goal(self, goal_repr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Fold one goal's representation into the sa-encoder's last layer: (W_g, b_g).

        logit_k = sum_l (x W + b)_{k,l} g_{k,l} = x (W_k g_k) + b_k . g_k, with x the last
        hidden layer: per step a (hidden x h) product instead of (hidden x h*repr_dim) and
        the inner products, i.e. about the actor's cost instead of five times it.
        """
        w, b = self.sa[-1]
        g = np.asarray(goal_repr, dtype=np.float32).reshape(self.bins, self.repr_dim)
        w_g = np.einsum('ikl,kl->ik', w.reshape(w.shape[0], self.bins, self.repr_dim), g)
        return np.ascontiguousarray(w_g), (b.reshape(self.bins, self.repr_dim) * g).sum(-1)

    def folded_logits(self, state, action, folded) -> np.ndarray:
        """(N, h) logits for the goal of ``fold_goal`` (the same as ``logits``, cheaper)."""
        x = np.concatenate([np.atleast_2d(state), np.atleast_2d(action)], axis=-1)
        x = np.asarray(x, dtype=np.float32)
        for w, b in self.sa[:-1]:
            x = np.maximum(x @ w + b, 0.0)
        return x @ folded[0] + folded[1]


@dataclasses.dataclass(frozen=True)
class Forecast:
    """One reach forecast; steps are control steps, seconds are sim time (steps x dt)."""

    distribution: np.ndarray      # (h,) Eq. 6; [k] = P(H = k+1 | reached), last: H >= h
    expected_steps: float
    p50_steps: int
    p90_steps: int
    log_q: float
    probability: float | None     # calibrated P(reach within an episode); None: no map
    control_dt: float
    goal_position: tuple | None = None  # the goal (world, m) the forecast is about
    eta_steps: float | None = None      # calibrated steps to first arrival; None: no map

    @property
    def bins(self) -> int:
        return len(self.distribution)

    def seconds(self, steps: float) -> float:
        return float(steps) * self.control_dt

    def fields(self) -> tuple[list[str], list[float]]:
        """Return the wire format of ``reach_forecast``: (labels, values); see the README."""
        labels = ['expected_steps', 'p50_steps', 'p90_steps', 'expected_s', 'p50_s', 'p90_s',
                  'log_q']
        values = [self.expected_steps, self.p50_steps, self.p90_steps,
                  self.seconds(self.expected_steps), self.seconds(self.p50_steps),
                  self.seconds(self.p90_steps), self.log_q]
        if self.probability is not None:
            labels.append('p_reach')
            values.append(self.probability)
        if self.eta_steps is not None:
            labels += ['eta_steps', 'eta_s']
            values += [self.eta_steps, self.seconds(self.eta_steps)]
        if self.goal_position is not None:
            labels += ['goal_x', 'goal_y', 'goal_z']
            values += [float(v) for v in self.goal_position]
        labels += bin_labels(self.bins)
        values += [float(p) for p in self.distribution]
        return labels, [float(v) for v in values]

    def label(self) -> str:
        """Return a one-line summary, as the goal marker shows it."""
        def steps(k):
            return f'{k}+' if k >= self.bins else f'{k}'
        # The calibrated time to arrival where the map has one, then Eq. 6's spread.
        eta, spread = ((self.eta_steps, 'Eq. 6 90 %') if self.eta_steps is not None
                       else (self.expected_steps, '90 %'))
        text = (f'ETA {eta:.0f} steps ({self.seconds(eta):.2f} s), {spread} by '
                f'{steps(self.p90_steps)}')
        if self.probability is not None:
            text += f', P(reach) {self.probability:.2f}'
        return text


def bin_labels(bins: int) -> list[str]:
    """'p_1' .. 'p_{h-1}' and the catch-all 'p_{h}+'."""
    return [f'p_{k}' for k in range(1, bins)] + [f'p_{bins}+']


def forecast_from_fields(labels, values, control_dt: float) -> Forecast:
    """Parse the wire format back (what a subscriber does); ValueError if it is not one."""
    values = dict(zip(labels, values))
    bins = sorted((int(k[2:].rstrip('+')), k) for k in values if k.startswith('p_')
                  and k[2:].rstrip('+').isdigit())
    if not bins or not bins[-1][1].endswith('+'):
        raise ValueError('no p_1 .. p_h+ distribution in the forecast')
    goal = (tuple(values[k] for k in ('goal_x', 'goal_y', 'goal_z'))
            if 'goal_x' in values else None)
    try:
        return Forecast(np.array([values[k] for _, k in bins]), values['expected_steps'],
                        int(values['p50_steps']), int(values['p90_steps']), values['log_q'],
                        values.get('p_reach'), control_dt, goal, values.get('eta_steps'))
    except KeyError as exc:
        raise ValueError(f'forecast without {exc.args[0]}') from None


def summarise(logits: np.ndarray, gamma: float, prior: np.ndarray | None = None):
    """
    Eq. 6 distributions, expected steps, 50 %/90 % steps and Eq. 12 log Q of (N, h) logits.

    Returns (distribution (N, h), expected (N,), p50 (N,), p90 (N,), log_q (N,)). Eq. 6 is
    invariant to a common factor of a row's ratios, so each row is shifted by its largest
    logit before ``exp`` (no overflow for large logits). ``prior`` may pass the geometric
    prior of (h, gamma) computed once.
    """
    logits = np.asarray(logits, dtype=np.float64)
    if logits.ndim != 2 or logits.shape[1] < 2:
        raise ValueError(f'logits must be (N, h) with h >= 2, got {logits.shape}')
    h = logits.shape[1]
    top = logits.max(1, keepdims=True)
    ratios = np.exp(logits - top)
    distribution = calibration.eq6_distribution(ratios, gamma)
    expected = distribution @ np.arange(1.0, h + 1)
    cumulative = np.cumsum(distribution, axis=1)
    # Smallest k with P(H <= k) >= q; the catch-all (k = h) when the bins before do not get there.
    p50 = 1 + np.minimum((cumulative < 0.5 - 1e-12).sum(1), h - 1)
    p90 = 1 + np.minimum((cumulative < 0.9 - 1e-12).sum(1), h - 1)
    # Eq. 12 from the same shifted ratios: log sum_k P(k) w_k = top + log sum_k P(k) w_k / e^top.
    if prior is None:
        prior = calibration.geometric_prior(h, gamma)
    log_q = top[:, 0] + np.log(ratios @ prior)
    return distribution, expected, p50, p90, log_q


# What a calibration map may be a function of: numbers the forecaster computes anyway for one
# (state, action, goal), with the direction in which P(reach) may move as each grows (+1 up,
# -1 down, 0 either): the fit keeps to it (``training.calibration.fit_logistic``'s signs).
FEATURES = {
    'log_q': (+1, 'Eq. 12 log Q'),
    'expected_steps': (-1, 'the mean of Eq. 6 (steps, the catch-all counted as h)'),
    'p50_steps': (-1, 'the steps by which arrival is 50 % likely given arrival'),
    'p90_steps': (-1, 'the steps by which arrival is 90 % likely given arrival'),
    'catch_all': (0, "Eq. 6's share of the catch-all bin (h or more steps)"),
    'goal_distance': (-1, "the straight-line distance in the task's goal space between the "
                          "goal and the state's own goal half (goal_from_state): for a reach "
                          "task the gripper's distance to the target"),
}
# On maze2d_stochastic's held-out goals the Eq. 6 summaries added nothing to these two (the
# expected steps and the catch-all share are nearly collinear and took opposite weights);
# ``--features`` adds them (docs/RESULTS.md, "Reach forecast").
DEFAULT_FEATURES = ('log_q', 'goal_distance')
REFIT = 'dnce forecast --task {task} --calibrate'


def forecast_features(spec, distribution, expected, p50, p90, log_q, states, goals) -> dict:
    """Return the ``FEATURES`` of N rows from ``summarise``'s outputs, states and goal halves."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    goals = np.atleast_2d(np.asarray(goals, dtype=np.float64))
    return {'log_q': np.asarray(log_q, np.float64),
            'expected_steps': np.asarray(expected, np.float64),
            'p50_steps': np.asarray(p50, np.float64),
            'p90_steps': np.asarray(p90, np.float64),
            'catch_all': np.asarray(distribution, np.float64)[:, -1],
            'goal_distance': np.linalg.norm(spec.goal_from_state(states) - goals, axis=-1)}


def feature_matrix(values: dict, features, known, what: str) -> np.ndarray:
    """Return the (N, F) float matrix of ``features`` (names checked against ``known``)."""
    unknown = [f for f in features if f not in known]
    if unknown or not features:
        raise ValueError(f'unknown {what} feature(s) {unknown or "(none)"}: choose from '
                         f'{", ".join(known)}')
    missing = [f for f in features if f not in values]
    if missing:
        raise ValueError(f'{what} map needs the features {missing}')
    return np.stack([np.asarray(values[f], np.float64).ravel() for f in features], axis=1)


def clip_standardise(X: np.ndarray):
    """
    Return (low, high, mean, scale, constant, Z) of an (N, F) feature matrix, as the maps fit.

    Each feature is clipped to its 1st..99th percentile (a forecast beyond what the fit saw is
    treated as the nearest one it saw) and standardised; a constant feature keeps scale 1 and
    is flagged in ``constant``.
    """
    low, high = np.percentile(X, 1, axis=0), np.percentile(X, 99, axis=0)
    clipped = np.clip(X, low, high)
    mean, scale = clipped.mean(0), clipped.std(0)
    constant = scale <= 1e-12 * np.maximum(1.0, np.abs(mean))
    scale = np.where(constant, 1.0, scale)
    return low, high, mean, scale, constant, (clipped - mean) / scale


# The steps to first arrival grow where P(reach) falls: the signs of ``FEATURES`` reversed.
ETA_SIGNS = {name: -sign for name, (sign, _) in FEATURES.items()}
# On maze2d_stochastic's held-out goals these three ranked the observed steps best
# (docs/RESULTS.md, "Reach forecast"); more features did not help.
DEFAULT_ETA_FEATURES = ('log_q', 'goal_distance', 'expected_steps')


class EtaMap:
    """
    The steps to first arrival given arrival, from the forecast's features, fitted on rollouts.

        log(1 + eta) = bias + sum_f weight_f * (clip(x_f, low_f, high_f) - mean_f) / scale_f

    Eq. 6's mean is the mean offset at which the state *is* the goal; for a policy that
    arrives and stays, that mass spreads over every step after the arrival, so it overstates
    the time to arrival several times (on the maze 33 against 8 observed). This map is fitted
    by sign-constrained least squares on the steps observed in held-out rollouts that reached
    their goal (``ETA_SIGNS``: it never falls as the goal gets farther or as Eq. 6's own steps
    grow, never rises with log Q). It is stored in the calibration file (key ``eta``).
    """

    def __init__(self, features, low, high, mean, scale, weight, bias: float,
                 meta: dict | None = None):
        self.features = tuple(str(f) for f in features)
        unknown = [f for f in self.features if f not in ETA_SIGNS]
        if not self.features or unknown:
            raise ValueError(f'unknown ETA feature(s) {unknown or "(none)"}: this version '
                             f'computes {", ".join(ETA_SIGNS)}')
        n = len(self.features)

        def column(values, name, none=None):
            # JSON has no infinity: an open clip bound is stored as null (``none``).
            try:
                out = np.array([none if v is None else v for v in values], dtype=np.float64)
            except (TypeError, ValueError):
                out = np.empty(0)
            if out.shape != (n,) or np.any(np.isnan(out)) or (
                    none is None and not np.all(np.isfinite(out))):
                raise ValueError(f'ETA map {name} must hold {n} finite numbers')
            return out
        self.low, self.high = column(low, 'low', -np.inf), column(high, 'high', np.inf)
        self.mean, self.scale = column(mean, 'mean'), column(scale, 'scale')
        self.weight = column(weight, 'weight')
        if np.any(self.low > self.high) or np.any(self.scale <= 0):
            raise ValueError('ETA map bounds must have low <= high and scales > 0')
        wrong = [f for f, w in zip(self.features, self.weight) if w * ETA_SIGNS[f] < 0]
        if wrong:
            raise ValueError(f'ETA map weights of {wrong} have the sign that would make the '
                             f'ETA move against them')
        self.bias = float(bias)
        if not math.isfinite(self.bias):
            raise ValueError('ETA map bias must be finite')
        self.meta = dict(meta or {})
        self._rows = list(zip(self.low.tolist(), self.high.tolist(), self.mean.tolist(),
                              (self.weight / self.scale).tolist()))

    def predict(self, values: dict) -> np.ndarray:
        """ETA in steps of N rows (a dict of feature arrays)."""
        x = feature_matrix(values, self.features, ETA_SIGNS, 'ETA')
        index = self.bias + ((np.clip(x, self.low, self.high) - self.mean) / self.scale) \
            @ self.weight
        return np.expm1(np.maximum(index, 0.0))

    def steps_one(self, values) -> float:
        """ETA in steps of one row, ``values`` in ``features`` order (floats)."""
        index = self.bias
        for v, (lo, hi, mu, w) in zip(values, self._rows):
            index += w * (min(max(float(v), lo), hi) - mu)
        return math.expm1(max(index, 0.0))

    @classmethod
    def fit(cls, values: dict, steps, features=DEFAULT_ETA_FEATURES,
            meta: dict | None = None) -> 'EtaMap':
        """Fit on (features, observed steps to first arrival > 0) of reached goals."""
        from scipy.optimize import lsq_linear
        features = tuple(features)
        X = feature_matrix(values, features, ETA_SIGNS, 'ETA')
        y = np.asarray(steps, dtype=np.float64).ravel()
        if X.shape[0] != y.size or y.size < len(features) + 2:
            raise ValueError(f'fitting an ETA needs more reached goals than features + 1, got '
                             f'{y.size} for {len(features)} features')
        if not np.all(np.isfinite(X)) or not np.all(np.isfinite(y)) or np.any(y < 0):
            raise ValueError('fitting an ETA needs finite features and steps >= 0')
        low, high, mean, scale, constant, Z = clip_standardise(X)
        signs = np.array([ETA_SIGNS[f] for f in features], dtype=np.float64)[~constant]
        target = np.log1p(y)
        fit = lsq_linear(np.c_[Z[:, ~constant], np.ones(y.size)], target,
                         bounds=(np.r_[np.where(signs > 0, 0.0, -np.inf), -np.inf],
                                 np.r_[np.where(signs < 0, 0.0, np.inf), np.inf]))
        weight = np.zeros(len(features))
        weight[~constant] = fit.x[:-1]
        bias = float(fit.x[-1])
        residual = target - (Z @ weight + bias)
        info = {'goals': int(y.size), 'mean_steps': float(y.mean()),
                'rms_log_residual': float(np.sqrt(np.mean(residual ** 2)))}
        return cls(features, low, high, mean, scale, weight, bias, {**(meta or {}), **info})

    def to_json(self) -> dict:
        finite = lambda a: [None if not math.isfinite(v) else v for v in a.tolist()]  # noqa
        return {'target': 'steps to first arrival, given arrival within the episode',
                'map': 'eta = expm1(max(0, bias + sum_f weight_f * (clip(x_f, low_f, high_f) '
                       '- mean_f) / scale_f))',
                **self.meta, 'features': list(self.features), 'low': finite(self.low),
                'high': finite(self.high), 'mean': self.mean.tolist(),
                'scale': self.scale.tolist(), 'weight': self.weight.tolist(), 'bias': self.bias}

    @classmethod
    def from_json(cls, data: dict) -> 'EtaMap':
        if not isinstance(data, dict):
            raise ValueError('its eta entry is not an object')
        keys = {'features', 'low', 'high', 'mean', 'scale', 'weight', 'bias', 'map'}
        try:
            return cls(data['features'], data['low'], data['high'], data['mean'],
                       data['scale'], data['weight'], data['bias'],
                       {k: v for k, v in data.items() if k not in keys})
        except KeyError as exc:
            raise ValueError(f'its eta entry has no {exc.args[0]!r}') from None


class CalibrationMap:
    """
    P(goal reached within an episode's length) from the forecast's features, fitted on rollouts.

    P = interp(score, knots, probability): a non-decreasing piecewise-linear map (isotonic
    knots, flat beyond the ends) of one score, the linear index

        score = bias + sum_f weight_f * (clip(x_f, low_f, high_f) - mean_f) / scale_f

    over the named ``features`` (``FEATURES``). The weights keep the signs of ``FEATURES``, so
    P(reach) never falls as log Q grows or rises as the goal gets farther. A map of log Q
    alone with the identity index (no weights) is the first format's map
    (``dnce_reach_calibration/1``, still read). Evaluation is numpy (``predict``) or plain
    Python floats for one forecast (``probability_one``).
    """

    def __init__(self, knots, probability, meta: dict | None = None,
                 features=('log_q',), low=None, high=None, mean=None, scale=None,
                 weight=None, bias: float = 0.0, eta: EtaMap | None = None):
        self.eta = eta  # the calibrated ETA fitted with this map, if any
        x = np.asarray(knots, dtype=np.float64).ravel()
        y = np.asarray(probability, dtype=np.float64).ravel()
        if x.size == 0 or x.shape != y.shape:
            raise ValueError(f'a calibration map needs as many probabilities as score knots '
                             f'(got {x.size} and {y.size})')
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError('calibration knots must be finite')
        if np.any(np.diff(x) < 0) or np.any(np.diff(y) < -1e-12):
            raise ValueError('calibration knots must be sorted by score and non-decreasing')
        if np.any((y < 0) | (y > 1)):
            raise ValueError('calibration probabilities must lie in [0, 1]')
        self.features = tuple(str(f) for f in features)
        unknown = [f for f in self.features if f not in FEATURES]
        if not self.features or unknown:
            raise ValueError(f'unknown calibration feature(s) {unknown or "(none)"}: this '
                             f'version computes {", ".join(FEATURES)}')
        n = len(self.features)
        self.identity = weight is None
        if self.identity and n != 1:
            raise ValueError('a map of several features needs their weights')

        def column(values, default, name, bound=False):
            out = np.full(n, default, np.float64) if values is None else \
                np.asarray(values, dtype=np.float64).ravel()
            if out.shape != (n,) or np.any(np.isnan(out)) or (
                    not bound and not np.all(np.isfinite(out))):
                raise ValueError(f'calibration {name} must hold {n} '
                                 f'{"numbers" if bound else "finite values"}')
            return out
        self.low = column(low, -np.inf, 'low', bound=True)
        self.high = column(high, np.inf, 'high', bound=True)
        self.mean = column(mean, 0.0, 'mean')
        self.scale = column(scale, 1.0, 'scale')
        self.weight = column(weight, 1.0, 'weight')
        if np.any(self.low > self.high) or np.any(self.scale <= 0):
            raise ValueError('calibration bounds must have low <= high and scales > 0')
        wrong = [f for f, w in zip(self.features, self.weight) if w * FEATURES[f][0] < 0]
        if not self.identity and wrong:
            raise ValueError(f'calibration weights of {wrong} have the sign that would make '
                             f'P(reach) move against them')
        self.bias = float(bias)
        if not math.isfinite(self.bias):
            raise ValueError('calibration bias must be finite')
        self.knots, self.probability, self.meta = x, y, dict(meta or {})
        # Plain-float copies for the one-forecast path (no numpy call overhead).
        self._rows = list(zip(self.low.tolist(), self.high.tolist(), self.mean.tolist(),
                              (self.weight / self.scale).tolist()))
        self._knots, self._probs = x.tolist(), y.tolist()

    # -- evaluation -----------------------------------------------------------------------
    def _matrix(self, values) -> np.ndarray:
        if isinstance(values, dict):
            return feature_matrix(values, self.features, FEATURES, 'calibration')
        x = np.asarray(values, dtype=np.float64)
        if len(self.features) == 1 and x.ndim <= 1:
            return x.reshape(-1, 1)
        if x.ndim != 2 or x.shape[1] != len(self.features):
            raise ValueError(f'calibration map needs (N, {len(self.features)}) features '
                             f'{self.features}, got shape {x.shape}')
        return x

    def score(self, values) -> np.ndarray:
        """Return the index of N rows: a dict of feature arrays or (N, F) in ``features`` order."""
        x = self._matrix(values)
        if self.identity:
            return x[:, 0].copy()
        return self.bias + ((np.clip(x, self.low, self.high) - self.mean) / self.scale) \
            @ self.weight

    def predict(self, values) -> np.ndarray:
        return np.interp(self.score(values), self.knots, self.probability)

    def __call__(self, values) -> np.ndarray:
        """P(reach) of features (a dict, or log Q values for a map of log Q alone)."""
        out = self.predict(values)
        if not isinstance(values, dict) and np.ndim(values) == 0:
            return out[0]
        return out

    def probability_one(self, values) -> float:
        """P(reach) of one row, ``values`` in ``features`` order (floats)."""
        if self.identity:
            score = float(values[0])
        else:
            score = self.bias
            for v, (lo, hi, mu, w) in zip(values, self._rows):
                score += w * (min(max(float(v), lo), hi) - mu)
        knots, probs = self._knots, self._probs
        if score <= knots[0]:
            return probs[0]
        if score >= knots[-1]:
            return probs[-1]
        i = bisect.bisect_right(knots, score)
        x0, x1 = knots[i - 1], knots[i]
        return probs[i - 1] + (probs[i] - probs[i - 1]) * (score - x0) / (x1 - x0)

    # -- fitting ----------------------------------------------------------------------------
    @classmethod
    def fit(cls, log_q, success, meta: dict | None = None, prior: float = 1.0):
        """
        Isotonic fit of success on log Q alone (the first format's map).

        Each block's rate is shrunk by ``prior`` pseudo-counts (``prior`` / 2 successes and
        failures), so that a small block of only successes (or failures) does not claim
        exactly 1 (or 0).
        """
        x = np.asarray(log_q, dtype=np.float64).ravel()
        y = np.asarray(success, dtype=np.float64).ravel()
        if x.size < 2 or x.shape != y.shape:
            raise ValueError(f'fitting needs >= 2 (log Q, success) pairs, got {x.size} and '
                             f'{y.size}')
        if not np.all(np.isfinite(x)) or not np.all((y == 0) | (y == 1)):
            raise ValueError('fitting needs finite log Q and 0/1 successes')
        knots, probability = calibration.isotonic(x, y, prior=prior)
        meta = {**(meta or {}), 'pairs': int(x.size), 'success_rate': float(y.mean())}
        return cls(knots, probability, meta)

    @classmethod
    def fit_features(cls, values: dict, success, features=DEFAULT_FEATURES,
                     l2_grid=(1e-4, 1e-3, 1e-2, 1e-1), folds: int = 5, seed: int = 0,
                     prior: float = 1.0, meta: dict | None = None,
                     min_per_class: int = 10) -> 'CalibrationMap':
        """
        Fit the index and its isotonic map on (features, 0/1 success) rows.

        1. Each feature is clipped to its 1st..99th percentile (``low``, ``high``: a forecast
           beyond what the fit saw is treated as the nearest one it saw) and standardised.
        2. The index is a ridge logistic regression with ``FEATURES``' signs
           (``training.calibration.fit_logistic``); its penalty is chosen from ``l2_grid`` by
           ``folds``-fold cross-validated log loss.
        3. The isotonic map (``training.calibration.isotonic``) is fitted on out-of-fold
           scores, so that it calibrates the index as it scores rows it was not fitted on.

        With fewer than ``min_per_class`` successes or failures the features are not fitted
        (zero weights) and P is the shrunk success rate: a constant map.
        """
        features = tuple(features)
        X = feature_matrix(values, features, FEATURES, 'calibration')
        y = np.asarray(success, dtype=np.float64).ravel()
        if X.shape[0] != y.size or y.size < 2:
            raise ValueError(f'fitting needs >= 2 rows of features and successes, got '
                             f'{X.shape[0]} and {y.size}')
        if not np.all(np.isfinite(X)) or not np.all((y == 0) | (y == 1)):
            raise ValueError('fitting needs finite features and 0/1 successes')
        low, high, mean, scale, constant, Z = clip_standardise(X)
        signs = np.array([FEATURES[f][0] for f in features], dtype=np.float64)
        fitted = [f for f, c in zip(features, constant) if not c]
        info = {'pairs': int(y.size), 'success_rate': float(y.mean())}
        rng = np.random.default_rng(seed)
        fold = rng.permutation(y.size) % max(2, int(folds))
        successes = int(y.sum())
        if min(successes, y.size - successes) < min_per_class or not fitted:
            weight, bias = np.zeros(len(features)), 0.0
            knots, probability = calibration.isotonic(np.zeros(1), [y.mean()],
                                                      weights=[float(y.size)], prior=prior)
            info.update({'index': f'constant: {successes} successes and '
                                  f'{y.size - successes} failures are too few to fit '
                                  f'features (< {min_per_class} of one)'})
            return cls(knots, probability, {**(meta or {}), **info}, features, low, high,
                       mean, scale, weight, bias)
        Zf = Z[:, ~constant]
        sf = signs[~constant]

        def out_of_fold(l2):
            scores = np.empty(y.size)
            for k in range(int(fold.max()) + 1):
                test = fold == k
                w, b = calibration.fit_logistic(Zf[~test], y[~test], l2, sf)
                scores[test] = Zf[test] @ w + b
            return scores
        cv = {}
        for l2 in l2_grid:
            scores = out_of_fold(l2)
            cv[l2] = (calibration.log_loss(1 / (1 + np.exp(-scores)), y), scores)
        best = min(cv, key=lambda k: cv[k][0])
        w, bias = calibration.fit_logistic(Zf, y, best, sf)
        weight = np.zeros(len(features))
        weight[~constant] = w
        knots, probability = calibration.isotonic(cv[best][1], y, prior=prior)
        info.update({'l2': best, 'cv_log_loss': {f'{k:g}': round(v[0], 5)
                                                 for k, v in cv.items()},
                     'folds': int(fold.max()) + 1})
        if constant.any():
            info['constant_features'] = [f for f, c in zip(features, constant) if c]
        return cls(knots, probability, {**(meta or {}), **info}, features, low, high, mean,
                   scale, weight, bias)

    # -- files ------------------------------------------------------------------------------
    def to_json(self) -> dict:
        out = {'format': CALIBRATION_FORMAT,
               'target': 'goal reached within an episode\'s length (any step) from the '
                         'forecast\'s state',
               'map': 'P = interp(score, score_knots, probability) (flat beyond the ends); '
                      'score = bias + sum_f weight_f * (clip(x_f, low_f, high_f) - mean_f) / '
                      'scale_f, or x_0 itself when weight is null',
               **self.meta,
               'features': list(self.features)}
        finite = lambda a: [None if not math.isfinite(v) else v for v in a.tolist()]  # noqa
        out.update({'low': finite(self.low), 'high': finite(self.high),
                    'mean': self.mean.tolist(), 'scale': self.scale.tolist(),
                    'weight': None if self.identity else self.weight.tolist(),
                    'bias': self.bias,
                    'score_knots': self.knots.tolist(), 'probability': self.probability.tolist()})
        if self.eta is not None:
            out['eta'] = self.eta.to_json()
        return out

    def save(self, path: str | Path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + '.tmp')
        tmp.write_text(json.dumps(self.to_json(), indent=1) + '\n')
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> 'CalibrationMap':
        """
        Read a map (this format or the first, log Q knots); ValueError says what is wrong.

        A file of another format, or one that needs a feature this version does not compute,
        is refused with the command that refits it.
        """
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f'calibration map {path} is unreadable: {exc}') from None
        fmt = data.get('format') if isinstance(data, dict) else None
        refit = REFIT.format(task=data.get('task', 'T') if isinstance(data, dict) else 'T')
        if fmt not in (CALIBRATION_FORMAT, LEGACY_FORMAT):
            raise ValueError(f'calibration map {path} is not a {CALIBRATION_FORMAT} (or '
                             f'{LEGACY_FORMAT}) file (format {fmt!r}); refit it with '
                             f'`{refit}`')
        keys = {'format', 'log_q', 'score_knots', 'probability', 'features', 'low', 'high',
                'mean', 'scale', 'weight', 'bias', 'map', 'feature', 'eta'}
        meta = {k: v for k, v in data.items() if k not in keys}
        try:
            if fmt == LEGACY_FORMAT:  # knots of log Q: the identity index
                return cls(data['log_q'], data['probability'], {**meta, 'read_from': fmt})
            unknown = [f for f in data['features'] if f not in FEATURES]
            if unknown:
                raise ValueError(f'it needs feature(s) {unknown} that this version does not '
                                 f'compute (it computes {", ".join(FEATURES)}); refit it '
                                 f'with `{refit}`')

            def bound(values, inf):
                return None if values is None else [inf if v is None else v for v in values]
            eta = None if data.get('eta') is None else EtaMap.from_json(data['eta'])
            return cls(data['score_knots'], data['probability'], meta, data['features'],
                       bound(data.get('low'), -np.inf), bound(data.get('high'), np.inf),
                       data.get('mean'), data.get('scale'), data.get('weight'),
                       data.get('bias', 0.0), eta)
        except (KeyError, TypeError, ValueError) as exc:
            what = f'no {exc.args[0]!r}' if isinstance(exc, KeyError) else exc
            raise ValueError(f'calibration map {path}: {what}') from None


class ReachForecaster:
    """
    Forecasts for one task: ``set_goal`` once per goal, then ``forecast(state, action)``.

    ``forecast`` returns None (and counts it in ``non_finite``) when the critic gives a
    non-finite value, so that a bad forecast is never passed on.
    """

    def __init__(self, critic: NumpyCritic, spec, gamma: float,
                 calibration_map: CalibrationMap | None = None):
        self.critic, self.spec, self.gamma = critic, spec, float(gamma)
        self.calibration = calibration_map
        self.goal_repr = None
        self.non_finite = 0
        self.prior = calibration.geometric_prior(critic.bins, self.gamma)
        # The state entries that relabelling copies into the goal half (``goal_distance``).
        self._relabelled = np.asarray(spec.relabel_indices, dtype=np.int64)
        if (critic.sa_in, critic.g_in) != (spec.state_dim + spec.action_dim, spec.state_dim):
            raise ForecastUnavailable(
                f'critic input sizes {critic.sa_in}/{critic.g_in}, task {spec.name} needs '
                f'{spec.state_dim + spec.action_dim}/{spec.state_dim}')

    @property
    def bins(self) -> int:
        return self.critic.bins

    def set_goal(self, goal: np.ndarray) -> None:
        self.goal_repr = self.fold(goal)

    def fold(self, goal: np.ndarray):
        """
        Return what ``forecast`` needs of one goal: ``NumpyCritic.fold_goal`` and the distance.

        ``goal_from_state(s) - goal`` is ``gap0 + scatter(s[indices])`` (relabelling copies
        state entries into the same indices of the goal half), so the map's
        ``goal_distance`` is sqrt(c + |s[indices] + gap0[indices]|^2) with the rest of the
        gap (c) folded here once per goal: a step then costs ~2 us instead of ~12 us of
        ``goal_from_state``.
        """
        goal = np.asarray(goal, dtype=np.float64).ravel()
        with np.errstate(all='ignore'):
            folded = self.critic.fold_goal(self.critic.encode_goal(goal)[0])
        gap0 = self.spec.goal_from_state(np.zeros(self.spec.state_dim)) - goal
        rest = np.ones(gap0.size, dtype=bool)
        rest[self._relabelled] = False
        return (*folded, goal, float(gap0[rest] @ gap0[rest]), gap0[self._relabelled])

    def goal_distance(self, state, folded) -> float:
        """Return the ``goal_distance`` feature of one state for a ``fold``ed goal."""
        gap = np.asarray(state, dtype=np.float64)[self._relabelled] + folded[4]
        return math.sqrt(folded[3] + float(gap @ gap))

    def _values(self, names, state, folded, dist, expected, p50, p90, log_q) -> dict:
        """Return the features ``names`` of one forecast, as floats."""
        values = {}
        for name in names:
            if name == 'log_q':
                values[name] = log_q
            elif name == 'goal_distance':
                values[name] = self.goal_distance(state, folded)
            elif name == 'expected_steps':
                values[name] = expected
            elif name == 'catch_all':
                values[name] = float(dist[-1])
            elif name == 'p50_steps':
                values[name] = float(p50)
            else:  # p90_steps (the maps admit only FEATURES)
                values[name] = float(p90)
        return values

    def forecast(self, state, action, goal=None) -> Forecast | None:
        """Forecast for (state, action) and the goal of ``set_goal`` (or a ``fold``ed one)."""
        folded = self.goal_repr if goal is None else goal
        if folded is None:
            raise RuntimeError('no goal yet')
        logits = self.critic.folded_logits(state, action, folded)
        # One sum is finite only if every term is (NaN and inf propagate): cheaper than isfinite.
        if not math.isfinite(float(logits.sum())):
            self.non_finite += 1
            return None
        dist, expected, p50, p90, log_q = summarise(logits, self.gamma, self.prior)
        if not math.isfinite(float(log_q[0] + expected[0])):
            self.non_finite += 1
            return None
        probability = eta = None
        if self.calibration is not None:
            cal = self.calibration
            # Each feature once, for the P(reach) map and the ETA alike.
            names = dict.fromkeys(cal.features + (cal.eta.features if cal.eta else ()))
            values = self._values(names, state, folded, dist[0], float(expected[0]),
                                  int(p50[0]), int(p90[0]), float(log_q[0]))
            probability = cal.probability_one([values[f] for f in cal.features])
            if cal.eta is not None:
                eta = cal.eta.steps_one([values[f] for f in cal.eta.features])
        return Forecast(dist[0], float(expected[0]), int(p50[0]), int(p90[0]),
                        float(log_q[0]), probability, float(self.spec.control_dt), None, eta)

    def features(self, states, goals, summary) -> dict:
        """``forecast_features`` of N rows from ``summarise``'s output for them."""
        return forecast_features(self.spec, *summary, states, goals)

    def batch(self, states, actions, goals):
        """``summarise`` of N (state, action, goal) rows (for evaluation), and P(reach)."""
        logits = self.critic.logits(states, actions, self.critic.encode_goal(goals))
        out = summarise(logits, self.gamma)
        probability = None
        if self.calibration is not None:
            probability = self.calibration.predict(self.features(states, goals, out))
        return (*out, probability)


def load_forecaster(path: str | Path, spec) -> tuple[ReachForecaster | None, list[str]]:
    """
    Return the forecaster of a checkpoint and the warnings to log once at start.

    Never raises for a checkpoint the actor can use: without critic tensors (or for an
    algorithm whose critic is not Eq. 4's ratios) the forecast is off (None); without a
    readable calibration map only its probability is.
    """
    try:
        tensors, meta = ckpt.read_numpy(path)
    except ckpt.CheckpointError as exc:
        return None, [f'reach forecast off: {exc}']
    config = meta.get('config', {}) if isinstance(meta, dict) else {}
    algo = config.get('algo', 'dnce')
    if algo not in FORECAST_ALGOS:
        return None, [f'reach forecast off: checkpoint {path} is algo {algo!r}; Eq. 6 needs '
                      f'the per-bin ratios of one of {", ".join(FORECAST_ALGOS)}']
    if spec.is_image:
        return None, [f'reach forecast off: {spec.name} is an image task (its critic is a '
                      f'CNN; the numpy forecast covers state tasks)']
    try:
        critic = NumpyCritic({k: v for k, v in tensors.items() if k.startswith('critic.')},
                             int(config.get('bins', 21)))
        forecaster = ReachForecaster(critic, spec, float(config.get('gamma', 0.99)))
    except (ForecastUnavailable, KeyError, ValueError) as exc:
        return None, [f'reach forecast off: checkpoint {path}: {exc}']
    warnings = []
    cal = calibration_path(path)
    if cal.exists():
        try:
            forecaster.calibration = CalibrationMap.load(cal)
        except ValueError as exc:
            warnings.append(f'reach forecast without P(reach): {exc}')
        fitted = (forecaster.calibration.meta.get('checkpoint_counters')
                  if forecaster.calibration is not None else None)
        if fitted is not None and fitted != meta.get('counters', {}):
            forecaster.calibration = None  # a map of another training state would mislead
            warnings.append(f'reach forecast without P(reach): calibration map {cal} was '
                            f'fitted for this checkpoint at {fitted}, the checkpoint is now at '
                            f'{meta.get("counters")} (refit with `dnce forecast --task '
                            f'{spec.name} --checkpoint {path} --calibrate`)')
    else:
        warnings.append(f'reach forecast without P(reach): no calibration map {cal} (make '
                        f'one with `dnce forecast --task {spec.name} --calibrate`)')
    return forecaster, warnings
