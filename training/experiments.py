"""
The paper's claims as named experiments: grids of tasks x algorithms x seeds (``dnce experiment``).

An experiment is a list of cells (task, task variant, algorithm, config overrides) run for
several seeds at one env-step budget, then *measured* (a function per experiment that reads
the trained agent or its progress.csv) and aggregated per cell into ``results.csv`` (mean and
95 % t interval over seeds) plus PNG figures in the paper's form.

Layout under ``--out ROOT`` (default ``runs/experiments``)::

    ROOT/runs/<task>-<algo>-<hash>/seed<k>/   one training run (trainer output); shared by
                                              every experiment whose cell has the same config
    ROOT/<name>/grid.json                     what was asked (refused on --resume if changed)
    ROOT/<name>/measures/<run>-seed<k>.json   per-run measures
    ROOT/<name>/results.csv, *.png, exact.csv the aggregate

A run with ``summary.json`` is finished; one with a checkpoint but no summary was killed and
resumes from its checkpoint; measures are recomputed only when missing. With ``ray`` every
(cell, seed batch) is one Ray task that writes the same directories.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import json
import math
import os
import socket
import time
from pathlib import Path
from typing import Callable

import numpy as np

from training import calibration

CSV_COLUMNS = ('experiment', 'task', 'variant', 'algo', 'metric', 'mean', 'ci95_low',
               'ci95_high', 'ci95_half', 'seeds', 'seeds_expected', 'complete')

# Small networks for the 4- and 6-state toy MDPs: each episode has one decision (state 1),
# so a small entropy bonus (alpha) keeps both actions in the data; without it every
# algorithm's actor collapses onto whichever action it tried first (seen: DNCE trapped with
# alpha = 0, entropy -33 after 5k steps). The same settings for every algorithm.
TOY = {'hidden': (64, 64), 'repr_dim': 16, 'batch_size': 64, 'min_replay': 400,
       'replay_capacity': 20_000, 'alpha': 0.1, 'updates_per_env_step': 0.5,
       'eval_every': 1000, 'eval_episodes': 20}
# Table 1 networks and batch; fewer updates per step and an earlier start than the paper
# (1e4 random steps) so that a run fits a loaded 2-core machine.
REDUCED = {'min_replay': 2000, 'replay_capacity': 200_000, 'updates_per_env_step': 0.25,
           'eval_every': 2000, 'eval_episodes': 20}
# The manipulation grids: Table 1 as it stands, in bf16 GEMMs (fp32 master weights, losses and
# Adam) where they are native, as the shipped push policies were trained (1.8x fp32 on an AMX
# CPU, docs/RESULTS.md); fp32 on CPUs that only emulate bf16, where it is 3x slower.
MANIPULATION = {'precision': 'auto'}
# The algorithms of the claims first: a grid stopped early (seed-major) has them.
ALL_ALGOS = ('dnce', 'cnce', 'mc_regression', 'distance_classifier', 'c_learning', 'dnce_tc',
             'dnce_tc1', 'ensemble')


@dataclasses.dataclass(frozen=True)
class Cell:
    """One (task, variant, algorithm) of a grid, run for every seed."""

    task: str
    algo: str
    variant: tuple = ()        # task constructor kwargs, e.g. (('p', 0.5),)
    overrides: tuple = ()      # TrainConfig overrides as (key, value) pairs

    @property
    def variant_label(self) -> str:
        return ','.join(f'{k}={v}' for k, v in self.variant) or '-'


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A named grid and what to measure on each of its runs."""

    name: str
    figure: str
    claim: str
    cells: tuple[Cell, ...]
    steps: int                 # default env steps per run (this machine's budget)
    paper_steps: int           # the paper's budget (0: the paper trains nothing here)
    measure: str               # name of a function in MEASURES
    seeds: int = 5
    # True when the cells' overrides only shrink the budget (REDUCED): the paper-scale grid
    # drops them and runs Table 1 as it stands.
    reduced: bool = False

    def only_tasks(self, task_names) -> 'Experiment':
        """
        Return the grid of these tasks' cells only, named ``<name>-<task>+<task>``.

        A panel of a figure, for a machine that cannot run the whole grid. Its own name keeps
        its grid.json, measures and results apart from the whole grid's; the runs under
        ROOT/runs are the same and shared.
        """
        names = list(dict.fromkeys(task_names))
        known = sorted({c.task for c in self.cells})
        unknown = [t for t in names if t not in known]
        if not names or unknown:
            raise ValueError(f'experiment {self.name} has no task {", ".join(unknown) or "(none)"}'
                             f'; its tasks: {", ".join(known)}')
        cells = tuple(c for c in self.cells if c.task in names)
        return dataclasses.replace(self, name=f'{self.name}-{"+".join(names)}', cells=cells)

    def paper_scale(self) -> 'Experiment':
        """Return this grid at the paper's budget (Table 1 config, ``paper_steps``)."""
        cells = self.cells
        if self.reduced:
            cells = tuple(dataclasses.replace(c, overrides=()) for c in cells)
        return dataclasses.replace(self, cells=cells, steps=self.paper_steps or self.steps)


def _cells(tasks_variants, algos, overrides) -> tuple[Cell, ...]:
    items = tuple(sorted(overrides.items()))
    return tuple(Cell(task, algo, tuple(variant), items)
                 for task, variant in tasks_variants for algo in algos)


P_GRID = (0.1, 0.5, 0.9)
EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment('prop1', 'Fig. 2 (Prop. 1)',
               'toy_trap: MC distance picks the risky a1; the optimal Q (Eq. 12, DNCE) picks '
               'a2 whenever p < gamma; regret of a1 = gamma(gamma-p)/(1-gamma) (88.1 at p=0.1)',
               _cells([('toy_trap', (('p', p),)) for p in P_GRID],
                      ('mc_regression', 'distance_classifier', 'cnce', 'dnce'), TOY),
               steps=4000, paper_steps=0, measure='prop1'),
    Experiment('prop2', 'Prop. 2 (Fig. 1b)',
               'toy_chain: MC regression learns d(1,2) = d(2,6) = 1 but d(1,6) = '
               '(2p^2+3(1-p))/(p^2+1-p) > 2: the triangle inequality fails',
               _cells([('toy_chain', (('p', p), ('end_at_goal', True))) for p in P_GRID],
                      ('mc_regression', 'dnce'), TOY),
               steps=2000, paper_steps=0, measure='prop2'),
    Experiment('maze', 'Fig. 10',
               'maze2d_stochastic: DNCE succeeds >= 20 points more often than MC regression',
               _cells([('maze2d_stochastic', ())], ('dnce', 'mc_regression'), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='success', reduced=True),
    Experiment('fetch_reach_all', 'Figs. 3, 4, 11 (fetch_reach panels)',
               'fetch_reach: DNCE on par with CNCE and C-learning; MC regression succeeds at '
               'fetch_reach; the distance classifier fails',
               _cells([('fetch_reach', ())], ALL_ALGOS, REDUCED),
               steps=8000, paper_steps=1_000_000, measure='success', reduced=True),
    Experiment('predictions', 'Figs. 5, 13',
               'Eq. 6-normalised DNCE predictions peak at the true offset (clear diagonal in '
               'the confusion matrix over 1000 states); reliability and ECE are ours',
               _cells([('fetch_reach', ()), ('maze2d_stochastic', ())], ('dnce',), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='predictions', reduced=True),
    Experiment('optimisation', 'Fig. 8',
               'actor and critic losses and gradient norms of CNCE and DNCE stay stable',
               _cells([('fetch_reach', ())], ('cnce', 'dnce'), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='optimisation', reduced=True),
    # The manipulation figures: Table 1 as it stands (1e4 random steps, one update per
    # step). ``steps`` is the least budget at which the claims can be judged; even that
    # is hours of a GPU per cell, so on a 2-core machine these run as resumable segments.
    Experiment('fig3', 'Fig. 3',
               'fetch_push, sawyer_push: DNCE succeeds where the MC distance methods '
               '(mc_regression, distance_classifier) fail',
               _cells([('fetch_push', ()), ('sawyer_push', ())],
                      ('dnce', 'mc_regression', 'distance_classifier'), MANIPULATION),
               steps=200_000, paper_steps=1_000_000, measure='success'),
    Experiment('fig4', 'Fig. 4',
               'DNCE beats CNCE and C-learning on fetch_push, sawyer_push, sawyer_bin; '
               'consistency reaches 60 % on fetch_push 2.8e5 steps sooner and adds +16 % / '
               '+13 % asymptotic success on sawyer_push / sawyer_bin',
               _cells([('fetch_push', ()), ('sawyer_push', ()), ('sawyer_bin', ())],
                      ('dnce', 'dnce_tc', 'cnce', 'c_learning'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success'),
    Experiment('fig6', 'Fig. 6 (App. D.1)',
               'DNCE beats TD3+HER on all but the easiest task (fetch_reach)',
               _cells([(t, ()) for t in ('fetch_reach', 'fetch_push', 'sawyer_push',
                                         'sawyer_bin')], ('dnce', 'td3_her'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success'),
    Experiment('fig7', 'Fig. 7 (App. D.1)',
               'DNCE beats goal-conditioned supervised learning (GCSL) on most tasks',
               _cells([(t, ()) for t in ('fetch_reach', 'fetch_push', 'sawyer_push',
                                         'sawyer_bin')], ('dnce', 'gcsl'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success'),
    Experiment('fig9', 'Fig. 9',
               'fetch_push: the last-layer ensemble is +10 % over CNCE, DNCE +7 % over the '
               'ensemble, DNCE + consistency +15 % over the ensemble',
               _cells([('fetch_push', ())], ('cnce', 'ensemble', 'dnce', 'dnce_tc'),
                      MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success'),
    Experiment('fig11', 'Fig. 11',
               '1-step consistency (Eq. 14) does not help, multi-step (Eq. 18) does',
               _cells([('fetch_push', ()), ('sawyer_push', ())],
                      ('dnce', 'dnce_tc1', 'dnce_tc'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success'),
    Experiment('fig12', 'Fig. 12',
               'sawyer_push: 11, 21, 51 or 101 bins perform alike',
               tuple(Cell('sawyer_push', 'dnce', (),
                          tuple(sorted({'bins': h, **MANIPULATION}.items())))
                     for h in (11, 21, 51, 101)),
               steps=200_000, paper_steps=1_000_000, measure='success'),
    Experiment('offsets', 'ours (beyond the paper)',
               "Eq. 6 / Eq. 12 with the replay's truncated offset law instead of Geom(gamma): "
               'calibration (ECE), catch-all share of labels and of Q, Q ranking',
               _cells([('fetch_reach', ()), ('maze2d_stochastic', ())], ('dnce',), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='offsets', reduced=True),
)}


def unknown_experiment_message(name: str) -> str:
    return f'unknown experiment {name!r}; valid experiments: {", ".join(EXPERIMENTS)}'


def get(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise KeyError(unknown_experiment_message(name))
    return EXPERIMENTS[name]


# -- statistics -------------------------------------------------------------------------------
def mean_ci(values, confidence: float = 0.95) -> dict:
    """
    Mean and Student-t confidence interval over seeds: mean +- t_{n-1} s / sqrt(n).

    NaN values (a run that did not report the metric) are left out and counted out of ``n``.
    One value gives an interval of NaN half-width (no spread to estimate).
    """
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    n = len(x)
    if n == 0:
        return {'mean': math.nan, 'low': math.nan, 'high': math.nan, 'half': math.nan, 'n': 0}
    mean = float(x.mean())
    if n == 1:
        return {'mean': mean, 'low': math.nan, 'high': math.nan, 'half': math.nan, 'n': 1}
    from scipy import stats
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return {'mean': mean, 'low': mean - half, 'high': mean + half, 'half': half, 'n': n}


# -- run identity ----------------------------------------------------------------------------
def run_config(cell: Cell, seed: int, steps: int):
    """Return the TrainConfig of one run of ``cell``."""
    from training.config import TrainConfig
    values = dict(cell.overrides)
    if 'hidden' in values:
        values['hidden'] = tuple(values['hidden'])
    config = TrainConfig(task=variant_task(cell.task, cell.variant), algo=cell.algo, seed=seed,
                         total_env_steps=int(steps), **values)
    config.validate()
    return config


def cell_id(cell: Cell, steps: int) -> str:
    """Directory name of a cell's runs: the same config shares runs across experiments."""
    key = json.dumps({'task': cell.task, 'algo': cell.algo, 'variant': list(cell.variant),
                      'overrides': [[k, list(v) if isinstance(v, tuple) else v]
                                    for k, v in cell.overrides], 'steps': int(steps)},
                     sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:8]
    variant = ''.join(f'_{k}{v}' for k, v in cell.variant)
    return f'{cell.task}{variant}-{cell.algo}-{digest}'


def _task_defaults(task: str) -> dict:
    import inspect

    from sim_bridge import tasks
    env_class = type(tasks.make(task))
    return {name: p.default for name, p in inspect.signature(env_class).parameters.items()
            if p.default is not inspect.Parameter.empty}


def variant_task(task: str, variant: tuple) -> str:
    """
    Registry name of ``task`` built with ``variant`` kwargs, registering it in this process.

    The trainer builds envs by name, so a variant (toy_trap with p = 0.5) becomes a task of
    its own, ``toy_trap@p=0.5``, with the same spec. A variant equal to the task's defaults
    is the task itself, so its checkpoints carry the plain name and can be shipped.
    """
    from sim_bridge import tasks
    if not variant:
        return task
    kwargs = dict(variant)
    end_at_goal = bool(kwargs.pop('end_at_goal', False))
    defaults = _task_defaults(task)
    unknown = sorted(set(kwargs) - set(defaults))
    if unknown:
        raise ValueError(f'task {task!r} has no parameter {unknown}; it has {sorted(defaults)}')
    if not end_at_goal and all(defaults[k] == v for k, v in kwargs.items()):
        return task
    name = task + '@' + ','.join(f'{k}={v}' for k, v in variant)
    if name not in tasks.SPECS:
        spec = dataclasses.replace(tasks.get_spec(task), name=name)

        def factory(**more):
            env = tasks.make(task, **{**kwargs, **more})
            return EndAtGoal(env) if end_at_goal else env
        tasks.register(spec, factory)
    return name


def _end_at_goal_class():
    import gymnasium as gym

    class _EndAtGoal(gym.Wrapper):
        """
        End the episode at the first success: the goal is then seen once, at its first visit.

        The toy MDPs keep absorbing goals for a fixed episode length, so a relabelled goal
        recurs at every later step and MC regression learns the mean relabelled offset, not
        the first-visit distance of Props. 1 and 2 ("the rollouts that reach the goal").
        """

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, reward, terminated or bool(info.get('is_success')), truncated, info

        def goal_distance(self):
            return self.env.unwrapped.goal_distance()
    return _EndAtGoal


def EndAtGoal(env):  # noqa: N802 (a class built on first use: gymnasium stays unimported)
    """Wrap ``env`` so that its episodes end at the first success."""
    return _end_at_goal_class()(env)


# -- running ---------------------------------------------------------------------------------
def grid_record(exp: Experiment, seeds: list[int], steps: int) -> dict:
    """Return what grid.json holds: everything that makes two grids the same."""
    return {'experiment': exp.name, 'steps': int(steps), 'seeds': list(seeds),
            'cells': [{'task': c.task, 'algo': c.algo, 'variant': dict(c.variant),
                       'overrides': {k: list(v) if isinstance(v, tuple) else v
                                     for k, v in c.overrides}} for c in exp.cells]}


def grid_difference(old: dict, new: dict) -> str:
    """Say how two grid records differ ('' when they are the same)."""
    problems = []
    for key in ('experiment', 'steps', 'seeds'):
        if old.get(key) != new.get(key):
            problems.append(f'{key}: {old.get(key)!r} in the directory, {new.get(key)!r} now')
    was = {json.dumps(c, sort_keys=True) for c in old.get('cells', [])}
    now = {json.dumps(c, sort_keys=True) for c in new.get('cells', [])}
    if was != now:   # the order of the cells does not make another grid
        gone, added = sorted(was - now), sorted(now - was)
        problems.append('cells differ' + (f'; only in the directory: {gone[:2]}' if gone else '')
                        + (f'; only now: {added[:2]}' if added else ''))
    return '; '.join(problems)


class GridMismatch(ValueError):
    """--resume on a directory made by another grid or config."""


def prepare(exp: Experiment, root: Path, seeds: list[int], steps: int, resume: bool) -> Path:
    """Create (or, with ``resume``, check) ROOT/<name>/grid.json; return ROOT/<name>."""
    out = Path(root) / exp.name
    record = grid_record(exp, seeds, steps)
    grid_file = out / 'grid.json'
    if grid_file.exists():
        old = json.loads(grid_file.read_text())
        difference = grid_difference(old, record)
        if not resume:
            raise GridMismatch(f'{out} already holds a grid of {old.get("experiment")!r}; pass '
                               f'--resume to continue it, or choose another --out')
        if difference:
            raise GridMismatch(f'--resume refused: {out} was made by another grid or config '
                               f'({difference})')
    elif resume and out.exists() and any(out.iterdir()):
        raise GridMismatch(f'--resume refused: {out} has no grid.json, it was not made by '
                           f'`dnce experiment {exp.name}`')
    out.mkdir(parents=True, exist_ok=True)
    grid_file.write_text(json.dumps(record, indent=1))
    return out


def run_dir(root: Path, cell: Cell, seed: int, steps: int) -> Path:
    return Path(root) / 'runs' / cell_id(cell, steps) / f'seed{seed}'


class NotTrained(RuntimeError):
    """With ``train=False``: the run has not finished training."""


def batches(cell: Cell, seeds: list[int]) -> bool:
    """Whether ``cell``'s seeds train side by side (``training.engine``)."""
    from sim_bridge import tasks
    from training import engine_checks
    config = run_config(cell, seeds[0], 1)
    return engine_checks.unsupported_reason(config, tasks.get_spec(config.task)) is None


def _segment(directory: Path) -> int:
    """Env steps of a run's last checkpoint (0: none): runs batched together share it."""
    from training import checkpoint
    path = directory / 'checkpoint.safetensors'
    if not path.exists():
        return 0
    return int(checkpoint.read_numpy(path)[1].get('counters', {}).get('env_steps', 0))


def train_cell(root: Path, cell: Cell, seeds: list[int], steps: int,
               device: str | None = None) -> None:
    """
    Train (or resume) the unfinished runs of ``cell`` for ``seeds``.

    Runs resumed from the same segment train in one process with batched updates, each into
    its own directory exactly as alone; a run another process holds raises RunBusy.
    """
    from training.trainer import train_runs
    groups: dict[int, list[int]] = {}
    for seed in seeds:
        directory = run_dir(root, cell, seed, steps)
        if not (directory / 'summary.json').exists():
            groups.setdefault(_segment(directory), []).append(seed)
    for segment, group in groups.items():
        with contextlib.ExitStack() as locks:
            dirs, configs = [], []
            for seed in group:
                directory = run_dir(root, cell, seed, steps)
                directory.mkdir(parents=True, exist_ok=True)
                locks.enter_context(_run_lock(directory))
                if (directory / 'summary.json').exists():
                    continue  # finished by another process meanwhile
                config = run_config(cell, seed, steps)
                (directory / 'config.json').write_text(json.dumps(config.to_dict(), indent=1))
                dirs.append(directory)
                configs.append(config)
            if configs:
                train_runs(configs, dirs, resume=segment > 0, device=device, progress=False)


def run_one(root: str, exp_name: str, measure: str, cell: Cell, seed: int, steps: int,
            device: str | None = None, train_missing: bool = True,
            batch_seeds: tuple[int, ...] = ()) -> dict:
    """
    Train (or resume, or skip) one run, then measure it; returns the measures.

    ``batch_seeds``: other seeds of the cell to train with this one when the algorithm
    batches. Takes the measure's name rather than looking the experiment up, so a Ray worker
    needs nothing but these arguments.
    """
    directory = run_dir(Path(root), cell, seed, steps)
    config = run_config(cell, seed, steps)
    started = time.perf_counter()
    if not (directory / 'summary.json').exists():
        if not train_missing:
            raise NotTrained(str(directory))
        together = [seed] + [s for s in batch_seeds if s != seed]
        train_cell(Path(root), cell, together if batches(cell, together) else [seed], steps,
                   device)
    measure_file = Path(root) / exp_name / 'measures' / f'{directory.parent.name}-seed{seed}.json'
    if measure_file.exists():
        return json.loads(measure_file.read_text())
    summary = json.loads((directory / 'summary.json').read_text())
    values = MEASURES[measure](directory, cell, config, Path(root) / exp_name)
    record = {'task': cell.task, 'variant': cell.variant_label, 'algo': cell.algo,
              'seed': seed, 'run': str(directory), 'env_steps': summary['env_steps'],
              'train_wall_s': summary['wall_s'],
              'measure_wall_s': round(time.perf_counter() - started, 1), **values}
    measure_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = measure_file.with_suffix('.tmp')
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(measure_file)
    return record


class RunBusy(RuntimeError):
    """Another live process is training this run (two grids share a cell)."""


@contextlib.contextmanager
def _run_lock(directory: Path):
    # Runs are shared between experiments; two processes must not train one run at once.
    lock = directory / 'train.lock'
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            try:
                pid = int(lock.read_text() or 0)
                os.kill(pid, 0)
            except (ValueError, ProcessLookupError, FileNotFoundError):
                lock.unlink(missing_ok=True)   # left by a killed process
                continue
            except PermissionError:
                pass
            raise RunBusy(f'{directory} is being trained by process {pid}') from None
    else:
        raise RunBusy(f'could not lock {directory}')
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        yield
    finally:
        lock.unlink(missing_ok=True)


def _run_batch(root: str, exp_name: str, measure: str, cell: Cell, seeds: list[int],
               steps: int, device: str | None) -> list[dict]:
    # One cell's seeds: batched where the algorithm allows, else one after another.
    return [run_one(root, exp_name, measure, cell, seed, steps, device,
                    batch_seeds=tuple(seeds)) for seed in seeds]


def check_ray_address(address: str, timeout: float = 3.0) -> None:
    """Refuse an unreachable ``host:port`` quickly, before Ray is started or contacted."""
    if address in ('', 'local'):
        return
    target = address.split('://', 1)[-1]
    host, _, port = target.rpartition(':')
    if not host or not port.isdigit():
        raise ConnectionError(f'Ray address {address!r} is not of the form host:port')
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(f'cannot reach Ray at {address}: {exc.strerror or exc}') from None


def run_grid(exp: Experiment, root: str | Path, seeds: list[int] | None = None,
             steps: int | None = None, resume: bool = False, ray_address: str | None = None,
             ray_init_kwargs: dict | None = None, device: str | None = None,
             progress: bool = True, on_run: Callable[[dict], None] | None = None,
             train_missing: bool = True) -> dict:
    """
    Run every (cell, seed) of ``exp`` not yet done, then aggregate; returns the aggregate.

    ``ray_address``: None runs here, one run after another; '' or 'local' starts a local
    Ray; otherwise ``host:port`` of a running cluster (checked first: an unreachable address
    raises ConnectionError and starts nothing). ``train_missing=False`` only measures the
    runs that have finished training (e.g. another grid's shared runs) and leaves the rest out
    of the aggregate, which then shows them as missing seeds.
    """
    seeds = list(range(exp.seeds)) if seeds is None else [int(s) for s in seeds]
    steps = exp.steps if steps is None else int(steps)
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f'seeds must be distinct integers >= 0, got {seeds}')
    if steps < 1:
        raise ValueError(f'steps must be >= 1, got {steps}')
    if ray_address not in (None, '', 'local'):
        check_ray_address(ray_address)
    for cell in exp.cells:   # refuse a bad config before anything runs
        run_config(cell, seeds[0], steps)
    root = Path(root)
    prepare(exp, root, seeds, steps, resume)
    from tqdm import tqdm
    total = len(exp.cells) * len(seeds)
    bar = tqdm(total=total, desc=exp.name, unit='run', disable=not progress)
    if ray_address is None:
        # Seed-major order: a grid stopped early still has every cell, with fewer seeds.
        queue = [(cell, seed) for seed in seeds for cell in exp.cells]
        while queue:
            busy = []
            for cell, seed in queue:
                bar.set_postfix_str(f'{cell.task} {cell.variant_label} {cell.algo} seed {seed}')
                try:
                    record = run_one(str(root), exp.name, exp.measure, cell, seed, steps,
                                     device, train_missing, batch_seeds=tuple(seeds))
                except NotTrained:
                    bar.update(1)
                    continue
                except RunBusy:
                    busy.append((cell, seed))   # another grid trains it: come back later
                    continue
                bar.update(1)
                if on_run:
                    on_run(record)
            if busy and len(busy) == len(queue):
                time.sleep(10)
            queue = busy
    else:
        import ray
        kwargs = dict(ray_init_kwargs or {})
        if ray_address not in ('', 'local'):
            kwargs['address'] = ray_address
        started_here = not ray.is_initialized()
        if started_here:
            ray.init(**kwargs)
        try:
            remote = ray.remote(num_cpus=1)(_run_batch)
            pending = [remote.remote(str(root.resolve()), exp.name, exp.measure, cell, seeds,
                                     steps, device)
                       for cell in exp.cells]
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for record in ray.get(done[0]):
                    bar.update(1)
                    if on_run:
                        on_run(record)
        finally:
            if started_here:
                ray.shutdown()
    bar.close()
    return aggregate(exp, root, seeds, steps)


# -- aggregation -----------------------------------------------------------------------------
def _records(exp: Experiment, root: Path, seeds: list[int], steps: int) -> dict:
    out = {}
    for cell in exp.cells:
        rows = []
        for seed in seeds:
            path = (root / exp.name / 'measures'
                    / f'{cell_id(cell, steps)}-seed{seed}.json')
            if path.exists():
                rows.append(json.loads(path.read_text()))
        out[cell] = rows
    return out


SKIP_KEYS = {'task', 'variant', 'algo', 'seed', 'run', 'arrays'}


def aggregate(exp: Experiment, root: str | Path, seeds: list[int] | None = None,
              steps: int | None = None) -> dict:
    """
    Write ROOT/<name>/results.csv (+ figures) from whatever runs have been measured.

    A cell with fewer seeds than asked is written with its seed count and complete = 0, and
    the return value says so; it is never reported as if complete.
    """
    root = Path(root)
    grid = json.loads((root / exp.name / 'grid.json').read_text())
    seeds = grid['seeds'] if seeds is None else seeds
    steps = grid['steps'] if steps is None else steps
    records = _records(exp, root, seeds, steps)
    rows = []
    for cell, runs in records.items():
        metrics = sorted({k for r in runs for k, v in r.items()
                          if k not in SKIP_KEYS and isinstance(v, (int, float))})
        for metric in metrics:
            stats = mean_ci([r.get(metric, math.nan) for r in runs])
            rows.append({'experiment': exp.name, 'task': cell.task,
                         'variant': cell.variant_label, 'algo': cell.algo, 'metric': metric,
                         'mean': stats['mean'], 'ci95_low': stats['low'],
                         'ci95_high': stats['high'], 'ci95_half': stats['half'],
                         'seeds': len(runs), 'seeds_expected': len(seeds),
                         'complete': int(len(runs) == len(seeds))})
    out = root / exp.name
    with open(out / 'results.csv', 'w', newline='') as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f'{v:.6g}' if isinstance(v, float) else v)
                             for k, v in row.items()})
    incomplete = [(c.task, c.variant_label, c.algo, len(r)) for c, r in records.items()
                  if len(r) < len(seeds)]
    figures = []
    try:
        figures = FIGURES.get(exp.measure, _no_figure)(exp, out, records, root, steps)
    except Exception as exc:  # a figure must not lose the table  # noqa: BLE001
        figures = [f'figure failed: {exc!r}']
    return {'experiment': exp.name, 'results': str(out / 'results.csv'), 'rows': rows,
            'incomplete': incomplete, 'figures': figures, 'seeds_expected': len(seeds)}


def summary_table(result: dict, metrics: tuple[str, ...] | None = None) -> str:
    """Format results.csv rows as a plain-text table: mean [95 % CI] (seeds)."""
    lines = []
    for row in result['rows']:
        if metrics and row['metric'] not in metrics:
            continue
        ci = ('' if not math.isfinite(row['ci95_half'])
              else f' [{row["ci95_low"]:.3g}, {row["ci95_high"]:.3g}]')
        seeds = f'{row["seeds"]}/{row["seeds_expected"]} seeds'
        lines.append(f'{row["task"]:<20} {row["variant"]:<8} {row["algo"]:<20} '
                     f'{row["metric"]:<22} {row["mean"]:.4g}{ci} ({seeds})')
    return '\n'.join(lines)


# -- loading a trained run -------------------------------------------------------------------
def load_agent(directory: Path, config):
    """Load the trained Agent of a run directory, on the CPU."""
    import torch

    from sim_bridge import tasks
    from training import checkpoint
    from training.agent import Agent
    tensors, _ = checkpoint.read(Path(directory) / 'checkpoint.safetensors')
    agent = Agent(tasks.get_spec(config.task), config, torch.device('cpu'))
    checkpoint.load_into(tensors, agent.modules_to_save())
    return agent


def _critic_logits(agent, state, goal, action=None):
    """Diagonal critic outputs (N, h) for states, goal states and (by default) the actor's mode."""
    import torch
    spec = agent.spec
    with torch.no_grad():
        s = torch.as_tensor(np.asarray(state, dtype=np.float32))
        g = torch.as_tensor(np.asarray(spec.goal_from_state(np.asarray(goal)), dtype=np.float32))
        if action is None:
            action = agent.actor.mode(agent.policy_obs(s, g))
        a = torch.as_tensor(np.asarray(action, dtype=np.float32))
        critic = agent.critic
        return critic.diagonal_logits(*critic.encode(s, a, g)).numpy().astype(np.float64)


def _read_progress(directory: Path) -> list[dict]:
    with open(Path(directory) / 'progress.csv') as f:
        rows = list(csv.DictReader(f))
    return [{k: (float(v) if v not in ('', None) else math.nan) for k, v in r.items()}
            for r in rows]


def _evaluate(agent, task: str, episodes: int, seed: int = 77_000) -> dict:
    from sim_bridge import tasks
    from training.evaluation import evaluate
    return evaluate(tasks.make(task), lambda o: agent.act(o, deterministic=True), episodes,
                    seed)


# -- measures --------------------------------------------------------------------------------
def measure_prop1(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Measure the action at state 1 toward goal 4, success (100 episodes) and exact regret."""
    from sim_bridge import tasks
    from training import quantities
    agent = load_agent(directory, config)
    env = tasks.make(config.task)
    obs, _ = env.reset(seed=0)
    action = int(np.argmax(agent.act(obs[None], deterministic=True)[0]))
    toy = env.unwrapped
    q = toy.optimal_q(toy.goal_state)[toy.start_state]
    p = dict(cell.variant).get('p', toy.p)
    return {'picks_a2': float(action == 1),
            'success': _evaluate(agent, config.task, 100)['success'],
            'regret': float(q.max() - q[action]),
            'regret_a1_exact': quantities.trap_regret(p, config.gamma)}


def measure_prop2(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Learned d(1,2), d(2,6), d(1,6) and the triangle gap d(1,6) - d(1,2) - d(2,6)."""
    import torch

    from training import quantities
    agent = load_agent(directory, config)
    eye = np.eye(agent.spec.state_dim)
    pairs = {'d12': (0, 1), 'd26': (1, 5), 'd16': (0, 5)}
    starts = np.stack([eye[s] for s, _ in pairs.values()])
    goals = np.stack([eye[g] for _, g in pairs.values()])
    logits = _critic_logits(agent, starts, goals)
    if cell.algo == 'mc_regression':
        d = logits[:, 0]
    else:   # Eq. 6 mean, the catch-all counted as h steps
        d = quantities.expected_distance(torch.as_tensor(logits), config.gamma).numpy()
    values = {name: float(v) for name, v in zip(pairs, d)}
    values['triangle_gap'] = values['d16'] - values['d12'] - values['d26']
    variant = dict(cell.variant)
    p = variant.get('p', 0.1)
    exact = (quantities.chain_mc_distances(p) if cell.algo == 'mc_regression'
             else quantities.chain_eq6_distances(p, config.gamma, config.bins,
                                                 first_visit=variant.get('end_at_goal', False)))
    values.update({f'{k}_exact': float(v) for k, v in exact.items()})
    values['triangle_gap_exact'] = exact['d16'] - exact['d12'] - exact['d26']
    return values


def measure_success(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Measure final success and steps to goal (50 episodes) and the best evaluation."""
    agent = load_agent(directory, config)
    result = _evaluate(agent, config.task, 50)
    progress = _read_progress(directory)
    return {'success': result['success'], 'steps_to_goal': result['steps_to_goal'],
            'final_distance': result['final_distance'],
            'best_eval_success': max(r['eval_success'] for r in progress)}


def _policy_replay(agent, task: str, episodes: int, seed: int):
    """Rollouts of the (stochastic) policy in a replay buffer, as training collects them."""
    from sim_bridge import tasks
    from training.replay import EpisodeReplay
    env = tasks.make(task)
    spec = agent.spec
    replay = EpisodeReplay(spec.state_dim, spec.action_dim, episodes * (spec.episode_steps + 1))
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        states, actions, done = [spec.state_from_obs(obs)], [], False
        while not done:
            action = agent.act(obs[None], deterministic=False)[0]
            obs, _, terminated, truncated, _ = env.step(action)
            states.append(spec.state_from_obs(obs))
            actions.append(action)
            done = terminated or truncated
        replay.add_episode(np.array(states), np.array(actions))
    return replay


def _ratios(logits: np.ndarray) -> np.ndarray:
    # Eq. 6 is invariant to a per-row factor: subtract the row max so exp cannot overflow.
    return np.exp(logits - logits.max(-1, keepdims=True))


def replay_prior(offsets: np.ndarray, bins: int) -> np.ndarray:
    """Estimate the replay's law of the offset bin (catch-all last) from sampled offsets."""
    counts = np.bincount(np.minimum(offsets, bins) - 1, minlength=bins).astype(np.float64)
    return counts / counts.sum()


def _prediction_data(directory: Path, config, pairs: int = 4000):
    agent = load_agent(directory, config)
    replay = _policy_replay(agent, config.task, episodes=max(40, 2 * pairs // 50), seed=55_000)
    rng = np.random.default_rng(config.seed + 1)
    batch = replay.sample(pairs, config.gamma, rng)
    logits = _critic_logits(agent, batch['state'], batch['future_state'], batch['action'])
    return agent, replay, batch, logits


def measure_predictions(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Figs. 5 and 13: per-bin predictions, confusion matrix, reliability and ECE (Eq. 6)."""
    agent, replay, batch, logits = _prediction_data(directory, config)
    dist = calibration.eq6_distribution(_ratios(logits), config.gamma)
    result = calibration.offset_ece(dist, batch['offset'])
    arrays = {'confusion': result['confusion'].tolist()}
    # The `offsets` variant beside the paper's form: Eq. 6 with the replay's offset law.
    law = replay_prior(batch['offset'], config.bins)
    # Pairs exactly 5 and 10 steps apart along the policy's own episodes.
    for gap in (5, 10):
        rows = []
        for start, steps in zip(replay.episode_start, replay.episode_steps):
            t = np.arange(0, steps - gap + 1)
            rows.append((start + t, start + t + gap))
        now = np.concatenate([r[0] for r in rows])[:1000]
        later = np.concatenate([r[1] for r in rows])[:1000]
        pair_logits = _critic_logits(agent, replay.states[now], replay.states[later],
                                     replay.actions[now])
        pair = calibration.eq6_distribution(_ratios(pair_logits), config.gamma)
        arrays[f'gap{gap}_mean'] = pair.mean(0).tolist()
        weighted = _ratios(pair_logits) * law
        arrays[f'gap{gap}_mean_replay_law'] = (weighted / weighted.sum(-1, keepdims=True)
                                               ).mean(0).tolist()
        arrays[f'gap{gap}_argmax_share'] = float(np.mean(pair.argmax(1) == gap - 1))
    tag = f'{directory.parent.name}-{directory.name}'
    (out / 'measures').mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / 'measures' / f'{tag}-pairs.npz', distributions=dist,
                        offsets=batch['offset'])
    diagonal = np.trace(result['confusion']) / result['confusion'].sum()
    return {'ece': result['ece'], 'argmax_accuracy': float(diagonal),
            'gap5_argmax_is_5': arrays['gap5_argmax_share'],
            'gap10_argmax_is_10': arrays['gap10_argmax_share'],
            'pairs': int(len(dist)), 'arrays': arrays}


def measure_offsets(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Eq. 6 and Eq. 12 with the replay's offset law against the paper's Geom(gamma) prior."""
    from scipy import stats
    _, _, batch, logits = _prediction_data(directory, config)
    bins, gamma = config.bins, config.gamma
    geometric = calibration.geometric_prior(bins, gamma)
    empirical = replay_prior(batch['offset'], bins)
    ratios = _ratios(logits)
    dist_geo = calibration.eq6_distribution(ratios, gamma)
    weighted = ratios * empirical
    dist_rep = weighted / weighted.sum(-1, keepdims=True)
    ece_geo = calibration.offset_ece(dist_geo, batch['offset'])['ece']
    ece_rep = calibration.offset_ece(dist_rep, batch['offset'])['ece']
    # Eq. 12 under each law, in log space: log Q = logsumexp(logit + log prior).
    with np.errstate(divide='ignore'):
        log_q_geo = _logsumexp(logits + np.log(geometric))
        log_q_rep = _logsumexp(logits + np.log(empirical))
        catch_geo = np.exp(logits[:, -1] + np.log(geometric[-1]) - log_q_geo)
        catch_rep = np.exp(logits[:, -1] + np.log(max(empirical[-1], 1e-300)) - log_q_rep)
    return {'ece_geometric': ece_geo, 'ece_replay_law': ece_rep,
            'catch_all_label_share': float(empirical[-1]),
            'catch_all_prior_geometric': float(geometric[-1]),
            'catch_all_share_of_q_geometric': float(catch_geo.mean()),
            'catch_all_share_of_q_replay_law': float(catch_rep.mean()),
            'q_rank_correlation': float(stats.spearmanr(log_q_geo, log_q_rep)[0]),
            'arrays': {'replay_prior': empirical.tolist(), 'geometric_prior': geometric.tolist()}}


def _logsumexp(x: np.ndarray) -> np.ndarray:
    top = x.max(-1, keepdims=True)
    return (top + np.log(np.exp(x - top).sum(-1, keepdims=True)))[..., 0]


OPTIMISATION_KEYS = ('critic_loss', 'actor_loss', 'critic_grad_norm', 'actor_grad_norm')


def measure_optimisation(directory: Path, cell: Cell, config, out: Path) -> dict:
    """Fig. 8: the last logged losses and gradient norms, and the final success."""
    progress = _read_progress(directory)
    last = progress[-1]
    values = {f'final_{k}': float(last.get(k, math.nan)) for k in OPTIMISATION_KEYS}
    values['eval_success'] = float(last['eval_success'])
    return values


MEASURES = {'prop1': measure_prop1, 'prop2': measure_prop2, 'success': measure_success,
            'predictions': measure_predictions, 'offsets': measure_offsets,
            'optimisation': measure_optimisation}


# -- figures ---------------------------------------------------------------------------------
def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    return plt


def _no_figure(*args) -> list[str]:
    return []


def _cell_stats(runs, metric):
    return mean_ci([r.get(metric, math.nan) for r in runs])


def _bars(ax, labels, stats, color=None):
    means = [s['mean'] for s in stats]
    errors = [0 if not math.isfinite(s['half']) else s['half'] for s in stats]
    ax.bar(range(len(labels)), means, yerr=errors, capsize=3, color=color)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=30, ha='right', fontsize=8)


def _grouped_bars(ax, records, metric):
    # x: the task variant (p); one bar per algorithm, with its 95 % CI and seed count.
    variants = sorted({c.variant_label for c in records})
    algos = list(dict.fromkeys(c.algo for c in records))
    width = 0.8 / len(algos)
    for j, algo in enumerate(algos):
        means, errors = [], []
        for variant in variants:
            runs = next((r for c, r in records.items()
                         if c.algo == algo and c.variant_label == variant), [])
            stats = _cell_stats(runs, metric)
            means.append(stats['mean'])
            errors.append(stats['half'] if math.isfinite(stats['half']) else 0)
        ax.bar(np.arange(len(variants)) + (j - (len(algos) - 1) / 2) * width, means, width,
               yerr=errors, capsize=2, label=algo)
    ax.set_xticks(range(len(variants)))
    ax.set_xticklabels(variants)
    ax.legend(fontsize=7)


def figures_prop1(exp, out, records, root, steps) -> list[str]:
    """Fig. 2: the exact MC distance and optimal Q over p, and what trained agents pick."""
    from training import quantities
    plt = _pyplot()
    gamma = 0.99
    grid = np.linspace(0.0, 0.99, 100)
    with open(out / 'exact.csv', 'w', newline='') as f:
        writer = csv.writer(f)
        writer.writerow(['p', 'mc_d_a1', 'mc_d_a2', 'q_a1', 'q_a2', 'regret_a1'])
        for p in np.round(np.linspace(0, 1, 21), 3):
            d = quantities.trap_mc_distances(p)
            q = quantities.trap_optimal_q(p, gamma)
            writer.writerow([p, d[0], d[1], f'{q[0]:.6g}', f'{q[1]:.6g}',
                             f'{quantities.trap_regret(p, gamma):.6g}'])
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    mc = np.array([quantities.trap_mc_distances(p) for p in grid])
    q = np.array([quantities.trap_optimal_q(p, gamma) for p in grid])
    axes[0].plot(grid, mc[:, 0], label='MC d(1, a1, 4)')
    axes[0].plot(grid, mc[:, 1], label='MC d(1, a2, 4)')
    axes[0].plot(grid, -q[:, 0], '--', label='-Q*(1, a1, 4)')
    axes[0].plot(grid, -q[:, 1], '--', label='-Q*(1, a2, 4)')
    axes[0].set_yscale('log')
    axes[0].set_xlabel('p')
    axes[0].set_title('exact (lower is preferred)')
    axes[0].legend(fontsize=7)
    _grouped_bars(axes[1], records, 'picks_a2')
    axes[1].set_title('trained: share of seeds picking a2 at state 1')
    axes[1].set_ylim(0, 1.05)
    _grouped_bars(axes[2], records, 'regret')
    ps = sorted({dict(c.variant).get('p') for c in records})
    axes[2].plot(range(len(ps)), [quantities.trap_regret(p, gamma) for p in ps], 'k_',
                 markersize=30, mew=2, label='regret of a1 (exact)')
    axes[2].legend(fontsize=7)
    axes[2].set_title('regret from the exact Q (95 % CI)')
    fig.tight_layout()
    fig.savefig(out / 'prop1.png', dpi=100)
    plt.close(fig)
    return [str(out / 'prop1.png'), str(out / 'exact.csv')]


def figures_prop2(exp, out, records, root, steps) -> list[str]:
    plt = _pyplot()
    cells = list(records)
    fig, axes = plt.subplots(1, len(cells), figsize=(3 * len(cells), 3.5), squeeze=False)
    for ax, cell in zip(axes[0], cells):
        names = ['d12', 'd26', 'd16']
        _bars(ax, names, [_cell_stats(records[cell], n) for n in names])
        exact = [_cell_stats(records[cell], n + '_exact')['mean'] for n in names]
        ax.plot(range(3), exact, 'r_', markersize=25, mew=2, label='exact')
        ax.set_title(f'{cell.algo} {cell.variant_label}', fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'prop2.png', dpi=100)
    plt.close(fig)
    return [str(out / 'prop2.png')]


def _curves(runs, key='eval_success'):
    """Mean and 95 % CI of a progress.csv column over seeds, at the shared env steps."""
    series = [_read_progress(r['run']) for r in runs if Path(r['run'], 'progress.csv').exists()]
    if not series:
        return [], [], []
    length = min(len(s) for s in series)
    x = [series[0][i]['env_steps'] for i in range(length)]
    stats = [mean_ci([s[i].get(key, math.nan) for s in series]) for i in range(length)]
    return x, [s['mean'] for s in stats], [s['half'] if math.isfinite(s['half']) else 0
                                           for s in stats]


def figures_success(exp, out, records, root, steps) -> list[str]:
    """
    Plot learning curves (Figs. 3, 4, 10 form): success vs env steps, mean and 95 % CI.

    A second row puts the same success against training wall-clock (each run's mean
    ``wall_s`` at the evaluation), what a user choosing between algorithms also pays.
    """
    plt = _pyplot()
    panels = list(dict.fromkeys((c.task, c.variant) for c in records))
    columns = max(len(panels), 1)
    fig, axes = plt.subplots(2, columns, figsize=(6 * columns, 7.5), squeeze=False)
    for cell, runs in records.items():
        x, mean, half = _curves(runs)
        if not x:
            continue
        wall = np.array(_curves(runs, 'wall_s')[1]) / 60.0
        column = panels.index((cell.task, cell.variant))
        mean, half = np.array(mean), np.array(half)
        changed = ','.join(f'{k}={v}' for k, v in cell.overrides
                           if k not in REDUCED and k not in TOY)
        label = f'{cell.algo}{" " + changed if changed else ""} ({len(runs)} seeds)'
        for ax, along in zip(axes[:, column], (np.array(x), wall)):
            ax.plot(along, mean, label=label)
            ax.fill_between(along, mean - half, mean + half, alpha=0.2)
    for column, (task, variant) in enumerate(panels):
        label = ','.join(f'{k}={v}' for k, v in variant)
        for ax, xlabel in zip(axes[:, column], ('environment steps',
                                                'training wall-clock [min] (mean over seeds)')):
            ax.set_xlabel(xlabel)
            ax.set_ylabel('success rate')
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f'{exp.name}: {task}{" " + label if label else ""}')
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f'{exp.name}.png', dpi=100)
    plt.close(fig)
    return [str(out / f'{exp.name}.png')]


def figures_predictions(exp, out, records, root, steps) -> list[str]:
    """Fig. 5 (per-bin predictions 5 and 10 steps apart), Fig. 13 (confusion), reliability."""
    plt = _pyplot()
    written = []
    for cell, runs in records.items():
        if not runs:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for ax, gap in zip(axes, (5, 10)):
            curves = np.array([r['arrays'][f'gap{gap}_mean'] for r in runs])
            bins = np.arange(1, curves.shape[1] + 1)
            ax.bar(bins, curves.mean(0), yerr=curves.std(0), capsize=2,
                   label='Eq. 6, Geom(gamma) prior (paper)')
            if all(f'gap{gap}_mean_replay_law' in r['arrays'] for r in runs):
                variant = np.array([r['arrays'][f'gap{gap}_mean_replay_law'] for r in runs])
                ax.plot(bins, variant.mean(0), 'o-', color='C1', ms=3,
                        label="Eq. 6, replay's offset law")
            ax.axvline(gap, color='r', ls='--', label=f'true offset {gap}')
            ax.set_xlabel('bin (steps; last = catch-all)')
            ax.set_ylabel('Eq. 6 probability')
            ax.legend(fontsize=7)
            ax.set_title(f'{cell.task}: goals {gap} steps ahead ({len(runs)} seeds)', fontsize=9)
        fig.tight_layout()
        path = out / f'fig5_{cell.task}.png'
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
        # Pool the seeds' (distribution, offset) pairs into one reliability diagram.
        dists, offsets = [], []
        for r in runs:
            tag = Path(r['run']).parent.name + '-' + Path(r['run']).name
            npz = out / 'measures' / f'{tag}-pairs.npz'
            if npz.exists():
                with np.load(npz) as data:
                    dists.append(data['distributions'])
                    offsets.append(data['offsets'])
        if dists:
            pooled = calibration.offset_ece(np.concatenate(dists), np.concatenate(offsets))
            path = out / f'fig13_reliability_{cell.task}.png'
            calibration.plot_reliability(
                pooled, path, f'{cell.task}: P(H <= k), {pooled["count"]} pairs, '
                f'{len(runs)} seeds')
            written.append(str(path))
    return written


def figures_optimisation(exp, out, records, root, steps) -> list[str]:
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(OPTIMISATION_KEYS), figsize=(16, 3.5))
    for ax, key in zip(axes, OPTIMISATION_KEYS):
        for cell, runs in records.items():
            x, mean, half = _curves(runs, key)
            if x and np.any(np.isfinite(mean)):
                mean, half = np.array(mean), np.array(half)
                ax.plot(x, mean, label=f'{cell.algo} ({len(runs)} seeds)')
                ax.fill_between(x, mean - half, mean + half, alpha=0.2)
        ax.set_title(key)
        ax.set_xlabel('environment steps')
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'fig8.png', dpi=100)
    plt.close(fig)
    return [str(out / 'fig8.png')]


def figures_offsets(exp, out, records, root, steps) -> list[str]:
    plt = _pyplot()
    cells = [c for c in records if records[c]]
    if not cells:
        return []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    labels, stats = [], []
    for cell in cells:
        for key in ('ece_geometric', 'ece_replay_law'):
            labels.append(f'{cell.task}\n{key[4:]}')
            stats.append(_cell_stats(records[cell], key))
    _bars(axes[0], labels, stats)
    axes[0].set_title('offset ECE of Eq. 6 (95 % CI)')
    for cell in cells:
        prior = np.array([r['arrays']['replay_prior'] for r in records[cell]]).mean(0)
        axes[1].plot(np.arange(1, len(prior) + 1), prior, 'o-', label=f'replay law, {cell.task}')
    geometric = records[cells[0]][0]['arrays']['geometric_prior']
    axes[1].plot(np.arange(1, len(geometric) + 1), geometric, 'k--', label='Geom(gamma)')
    axes[1].set_yscale('log')
    axes[1].set_xlabel('offset bin (last = catch-all)')
    axes[1].set_title('law of the relabelled offset')
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'offsets.png', dpi=100)
    plt.close(fig)
    return [str(out / 'offsets.png')]


FIGURES = {'prop1': figures_prop1, 'prop2': figures_prop2, 'success': figures_success,
           'predictions': figures_predictions, 'optimisation': figures_optimisation,
           'offsets': figures_offsets}
