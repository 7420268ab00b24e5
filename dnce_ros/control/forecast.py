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
  a calibration map fitted on held-out rollouts can give (``CalibrationMap``, a JSON file
  shipped beside the checkpoint: ``<checkpoint stem>.calibration.json``).

Eq. 6 and the calibration measures are ``training.calibration``'s (numpy, no torch).
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from training import calibration
from training import checkpoint as ckpt

# Algorithms whose critic logits are Eq. 4's per-bin log ratios, so that Eq. 6 and 12 apply.
FORECAST_ALGOS = ('dnce', 'dnce_tc', 'dnce_tc1')
CALIBRATION_FORMAT = 'dnce_reach_calibration/1'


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
        text = (f'ETA {self.expected_steps:.0f} steps ({self.seconds(self.expected_steps):.2f} '
                f's), 90 % by {steps(self.p90_steps)}')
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
                        values.get('p_reach'), control_dt, goal)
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


class CalibrationMap:
    """
    log Q -> P(goal reached within an episode), monotone (isotonic), fitted on rollouts.

    Stored as knots (log Q, probability) with linear interpolation between them and the end
    values beyond; ``fit`` runs pool-adjacent-violators on (log Q, success) pairs and puts a
    knot at the mean log Q of each pooled block.
    """

    def __init__(self, log_q, probability, meta: dict | None = None):
        x = np.asarray(log_q, dtype=np.float64).ravel()
        y = np.asarray(probability, dtype=np.float64).ravel()
        if x.size == 0 or x.shape != y.shape:
            raise ValueError(f'a calibration map needs as many probabilities as log Q knots '
                             f'(got {x.size} and {y.size})')
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError('calibration knots must be finite')
        if np.any(np.diff(x) < 0) or np.any(np.diff(y) < -1e-12):
            raise ValueError('calibration knots must be sorted by log Q and non-decreasing')
        if np.any((y < 0) | (y > 1)):
            raise ValueError('calibration probabilities must lie in [0, 1]')
        self.log_q, self.probability, self.meta = x, y, dict(meta or {})

    def __call__(self, log_q) -> np.ndarray:
        return np.interp(np.asarray(log_q, dtype=np.float64), self.log_q, self.probability)

    @classmethod
    def fit(cls, log_q, success, meta: dict | None = None, prior: float = 1.0):
        """
        Isotonic fit of success on log Q; each block's rate is shrunk by ``prior`` pseudo-counts.

        The shrinkage (``prior`` / 2 successes and failures per block) keeps a small block of
        only successes (or failures) from claiming exactly 1 (or 0).
        """
        x = np.asarray(log_q, dtype=np.float64).ravel()
        y = np.asarray(success, dtype=np.float64).ravel()
        if x.size < 2 or x.shape != y.shape:
            raise ValueError(f'fitting needs >= 2 (log Q, success) pairs, got {x.size} and '
                             f'{y.size}')
        if not np.all(np.isfinite(x)) or not np.all((y == 0) | (y == 1)):
            raise ValueError('fitting needs finite log Q and 0/1 successes')
        order = np.argsort(x, kind='stable')
        x, y = x[order], y[order]
        blocks = []  # [sum_y, n, sum_x]
        for xi, yi in zip(x, y):
            blocks.append([yi, 1.0, xi])
            # Pool while the previous block's rate is not below this one's.
            while len(blocks) > 1 and (blocks[-2][0] * blocks[-1][1]
                                       >= blocks[-1][0] * blocks[-2][1]):
                s, n, sx = blocks.pop()
                blocks[-1][0] += s
                blocks[-1][1] += n
                blocks[-1][2] += sx
        knots_x = np.array([sx / n for _, n, sx in blocks])
        knots_y = np.array([(s + prior / 2) / (n + prior) for s, n, _ in blocks])
        knots_y = np.maximum.accumulate(knots_y)  # shrinkage can break ties' order
        meta = {**(meta or {}), 'pairs': int(x.size), 'success_rate': float(y.mean())}
        return cls(knots_x, knots_y, meta)

    def to_json(self) -> dict:
        return {'format': CALIBRATION_FORMAT, 'feature': 'log_q',
                'target': 'goal reached within an episode (any step)', **self.meta,
                'log_q': self.log_q.tolist(), 'probability': self.probability.tolist()}

    def save(self, path: str | Path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + '.tmp')
        tmp.write_text(json.dumps(self.to_json(), indent=1) + '\n')
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> 'CalibrationMap':
        """Read a map; ValueError names the file and what is wrong with it."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f'calibration map {path} is unreadable: {exc}') from None
        if not isinstance(data, dict) or data.get('format') != CALIBRATION_FORMAT:
            raise ValueError(f'calibration map {path} is not a {CALIBRATION_FORMAT} file')
        meta = {k: v for k, v in data.items() if k not in ('log_q', 'probability', 'format')}
        try:
            return cls(data['log_q'], data['probability'], meta)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f'calibration map {path}: {exc}') from None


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
        """Return what ``forecast`` needs of one goal (``NumpyCritic.fold_goal``)."""
        with np.errstate(all='ignore'):
            return self.critic.fold_goal(self.critic.encode_goal(goal)[0])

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
        probability = None
        if self.calibration is not None:
            probability = float(self.calibration(log_q[0]))
        return Forecast(dist[0], float(expected[0]), int(p50[0]), int(p90[0]),
                        float(log_q[0]), probability, float(self.spec.control_dt))

    def batch(self, states, actions, goals):
        """``summarise`` of N (state, action, goal) rows (for evaluation), and P(reach)."""
        logits = self.critic.logits(states, actions, self.critic.encode_goal(goals))
        out = summarise(logits, self.gamma)
        probability = self.calibration(out[-1]) if self.calibration is not None else None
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
