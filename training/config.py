"""
Training configuration: the one source of every hyper-parameter.

Each field of ``TrainConfig`` carries its help text and its valid range. The ``dnce train``
flags (``add_config_flags``), the learner_node parameter declarations (``ros_fields``, with
ranges) and the documented YAML (``config/dnce.yaml``, written by ``python -m
training.config --yaml``; a test keeps it equal) are all derived from it, so a new field
appears everywhere by being added here once. Defaults are the paper's Table 1.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import textwrap
import typing
from pathlib import Path

import yaml


def default_config_path() -> Path:
    """Return config/dnce.yaml: beside the sources, or in the installed package's share."""
    here = Path(__file__).resolve().parent.parent / 'config' / 'dnce.yaml'
    if here.exists():
        return here
    from ament_index_python.packages import get_package_share_directory
    return Path(get_package_share_directory('dnce_ros')) / 'config' / 'dnce.yaml'


def setting(default, doc: str, *, low=None, high=None, low_open: bool = False,
            high_open: bool = False, choices=None, flag: str | None = None,
            ros: bool = True):
    """
    Declare one hyper-parameter: default, help text and valid range.

    ``low``/``high`` bound numbers (``*_open``: the bound itself is excluded), ``choices``
    lists the valid strings or a callable returning them. ``flag`` is an extra, older flag
    name of ``dnce train`` (e.g. ``--steps``); ``ros=False`` keeps it out of learner_node's
    parameters (the node has its own parameter of that meaning).
    """
    metadata = dict(doc=doc, low=low, high=high, low_open=low_open, high_open=high_open,
                    choices=choices, flag=flag, ros=ros)
    if isinstance(default, (list, tuple)):
        return dataclasses.field(default_factory=lambda: tuple(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


# What a resumed run may change: its budget, its update-to-data ratio, how the update runs
# (precision, compile, seed batching, collection, metric reads) and how it is evaluated.
# Everything else shapes what the networks learn, and a resume that changes it is refused.
RESUMABLE_FIELDS = ('total_env_steps', 'updates_per_env_step', 'precision', 'compile',
                    'seed_batching', 'cpu_batched_families', 'collect', 'metrics_every',
                    'eval_every', 'eval_episodes')


# Named settings of ``dnce train --profile NAME``, each with what it was measured to do against
# Table 1 (docs/RESULTS.md, "Campaign runs"); the paper's settings stay the defaults. A flag
# given on the command line wins over its profile.
PROFILES: dict[str, tuple[dict, str]] = {
    'wallclock': ({'updates_per_env_step': 0.25},
                  'one update per four env steps: on fetch_push (seed 0, one thread) 0.30 '
                  'success after 1.0 h of wall-clock and 0.45 after 1.1 h, where Table 1 (one '
                  'update per step) was at 0.30 after 2.3 h and first above 0.6 after 2.7 h '
                  '(one seed each; the two-seed comparison of update-to-data 1 / 0.25 and '
                  'batch 256 / 1024 is not done)'),
}


def apply_profile(name: str | None, overrides: dict) -> dict:
    """Return ``overrides`` with profile ``name``'s values where no flag set them."""
    if name is None:
        return overrides
    if name not in PROFILES:
        raise ValueError(f'unknown profile {name!r}; profiles: {", ".join(PROFILES)}')
    values = dict(overrides)
    for key, value in PROFILES[name][0].items():
        if values.get(key) is None:
            values[key] = value
    return values


@dataclasses.dataclass
class TrainConfig:
    """Hyper-parameters of one training run (paper Table 1 as defaults)."""

    task: str = setting('fetch_reach', 'Task name from sim_bridge.tasks.TASKS.', ros=False)
    algo: str = setting(
        'dnce', 'Algorithm: dnce | dnce_tc (multi-step consistency, Eq. 18) | dnce_tc1 '
        '(1-step, Eq. 14) | cnce | c_learning | mc_regression | mc_regression_norm (with '
        "HER's input normaliser) | distance_classifier | distance_classifier_norm | "
        'ensemble | td3_her | gcsl (App. D.1 baselines) (training/algorithms.py, which '
        'validates the name).')
    seed: int = setting(0, 'Seed of networks, replay sampling and envs.', low=0)
    total_env_steps: int = setting(100_000, 'Total environment steps.', low=1, flag='--steps',
                                   ros=False)
    bins: int = setting(21, 'h, the number of critic bins; the last is the catch-all '
                        '(Eq. 10-11).', low=1)
    batch_size: int = setting(256, 'Batch size; negatives come from the other rows.', low=2)
    learning_rate: float = setting(3e-4, 'Adam learning rate, betas (0.9, 0.999).', low=0.0,
                                   low_open=True)
    gamma: float = setting(0.99, 'Discount of the future-state distribution.', low=0.0,
                           high=1.0, low_open=True, high_open=True)
    tau: float = setting(0.005, 'EMA rate of target networks (TD baselines only).', low=0.0,
                         high=1.0, low_open=True)
    hidden: tuple[int, ...] = setting((256, 256), 'Hidden layer widths of the policy and '
                                      'critic encoders.', low=1)
    repr_dim: int = setting(64, 'Critic representation size; the output is repr_dim x h.',
                            low=1)
    actor_random_goal_ratio: float = setting(
        0.5, "Share of actor goals replaced by other rows' goals.", low=0.0, high=1.0)
    replay_capacity: int = setting(1_000_000, 'Replay capacity in transitions.', low=1)
    min_replay: int = setting(10_000, 'Transitions collected (random actions) before the '
                              'first update.', low=0)
    num_envs: int = setting(4, 'Parallel actors (envs stepped in lockstep).', low=1)
    updates_per_env_step: float = setting(1.0, 'Gradient updates per environment step.',
                                          low=0.0, low_open=True)
    alpha: float = setting(0.0, 'Entropy coefficient; 0 for state tasks.', low=0.0)
    consistency_weight: typing.Optional[float] = setting(
        None, 'Temporal consistency weight; null = 1.0 for dnce_tc/dnce_tc1, else 0.', low=0.0)
    metrics_every: int = setting(10, 'Updates between reads of the losses, gradient norms and '
                                 'accuracy (logs, TensorBoard, the stop on a non-finite loss); '
                                 '1 reads every update.', low=1)
    eval_every: int = setting(5000, 'Environment steps between evaluations.', low=1)
    eval_episodes: int = setting(20, 'Episodes per evaluation (0 = no evaluation).', low=0)
    # Not a learner_node parameter: only dnce train batches updates (training.engine).
    precision: str = setting('fp32', 'GEMM precision of batched updates: fp32 | bf16 (fp32 '
                             'master weights, losses and Adam; bf16 falls back to fp32 where '
                             'unsupported) | auto (bf16 where the GPU or CPU multiplies it '
                             'natively, else fp32).', choices=('fp32', 'bf16', 'auto'),
                             ros=False)
    compile: str = setting(
        'auto', 'torch.compile the NCE-family losses (forward and backward; static shapes, '
        'the dense own-bin kernel): on | off | auto (on a GPU; off on a CPU, where eager is as '
        'fast: docs/RESULTS.md). A compile failure warns once and trains eagerly.',
        choices=('auto', 'on', 'off'), ros=False)
    collect: str = setting(
        'sync', 'How dnce train collects: sync (env steps and updates in turn, in the exact '
        'order of a seeded run) | parallel (a collector thread steps the envs beside the '
        'learner, the update-to-data ratio held on average; one run per process).',
        choices=('sync', 'parallel'), ros=False)
    seed_batching: str = setting(
        'auto', 'Seeds (or tasks) of one dnce train process updated in one batched call: on | '
        'off | auto (on a GPU, in bf16, and for cnce; DNCE on a CPU in fp32 updates its seeds '
        'one after another, as fast there and exactly its single runs: '
        'engine_checks.batching_pays).',
        choices=('auto', 'on', 'off'), ros=False)
    cpu_batched_families: str = setting(
        'cnce', 'With seed_batching auto on a CPU in fp32: the algorithm families (comma-'
        'separated, of dnce and cnce) whose seeds update in one batched call. The default is '
        "`dnce bench update`'s measurement (ratios.cnce_k5_batched_fp32_vs_one_by_one_fp32 "
        '1.33x, dnce 1.02x: docs/RESULTS.md); bench your CPU and set it.', ros=False)

    @classmethod
    def from_yaml(cls, path: str | Path | None = None, **overrides) -> 'TrainConfig':
        values: dict = {}
        if path is not None:
            text = Path(path).read_text()
            loaded = yaml.safe_load(text) or {}
            if not isinstance(loaded, dict):
                raise ValueError(f'{path}: expected a mapping of hyper-parameters')
            values.update(loaded)
        values.update({k: v for k, v in overrides.items() if v is not None})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f'unknown config keys {unknown}; valid keys: {sorted(names)}')
        if 'hidden' in values:
            values['hidden'] = tuple(int(v) for v in values['hidden'])
        config = cls(**values)
        config.validate()
        return config

    def __post_init__(self):
        if self.consistency_weight is None:
            from training.algorithms import ALGORITHMS
            algo = ALGORITHMS.get(self.algo)
            self.consistency_weight = 1.0 if algo is not None and algo.consistency else 0.0

    def validate(self) -> None:
        """Raise ValueError naming the first value outside its declared range."""
        for f in dataclasses.fields(self):
            problem = range_problem(f, getattr(self, f.name))
            if problem:
                raise ValueError(problem)
        if self.min_replay > self.replay_capacity:
            raise ValueError('min_replay cannot exceed replay_capacity')
        # Algorithm names and their requirements live in one registry.
        from training import algorithms
        algorithms.validate_config(self)

    def to_dict(self) -> dict:
        values = dataclasses.asdict(self)
        values['hidden'] = list(self.hidden)
        return values


# -- what is derived from the fields ----------------------------------------------------------
def _base_type(f: dataclasses.Field) -> type:
    """int, float, str, bool, or tuple (of ints) for a field's annotation."""
    hint = typing.get_type_hints(TrainConfig)[f.name]
    if typing.get_origin(hint) is typing.Union:  # Optional[X]
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    return tuple if typing.get_origin(hint) is tuple else hint


def range_problem(f: dataclasses.Field, value) -> str | None:
    """Return why ``value`` is outside the declared range of field ``f``, or None."""
    m = f.metadata
    if value is None:
        return None
    choices = m.get('choices')
    if choices is not None:
        valid = choices() if callable(choices) else choices
        if value not in valid:
            return f'{f.name} must be one of {", ".join(valid)}, got {value!r}'
        return None
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if isinstance(v, float) and not math.isfinite(v):
            return f'{f.name} must be finite, got {v}'
        low, high = m.get('low'), m.get('high')
        below = low is not None and (v <= low if m.get('low_open') else v < low)
        above = high is not None and (v >= high if m.get('high_open') else v > high)
        if not (below or above):
            continue
        if low is not None and high is not None:
            interval = (f'{"(" if m.get("low_open") else "["}{low}, {high}'
                        f'{")" if m.get("high_open") else "]"}')
            return f'{f.name} must be in {interval}, got {value}'
        if below:
            return f'{f.name} must be {">" if m.get("low_open") else ">="} {low}, got {value}'
        return f'{f.name} must be {"<" if m.get("high_open") else "<="} {high}, got {value}'
    return None


def fields() -> tuple[dataclasses.Field, ...]:
    return dataclasses.fields(TrainConfig)


def ros_fields() -> list[tuple[str, type, dict]]:
    """(name, base type, metadata) of every field that learner_node declares as a parameter."""
    return [(f.name, _base_type(f), dict(f.metadata)) for f in fields() if f.metadata['ros']]


def coerce(name: str, value):
    """Convert a YAML/ROS value to the field's type (a float field accepts an int)."""
    f = next((f for f in fields() if f.name == name), None)
    if f is None:
        raise ValueError(f'unknown config key {name!r}; valid keys: '
                         f'{", ".join(x.name for x in fields())}')
    base = _base_type(f)
    if isinstance(value, str) and base is not str:
        # The text of a ROS -p value ('[128, 128]', '6e-4'); YAML alone reads 6e-4 as a string.
        value = float(value) if base is float else yaml.safe_load(value)
    if value is None:
        return None
    if base is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if base is tuple:
        return tuple(int(v) for v in value)
    return value


def add_config_flags(parser: argparse.ArgumentParser, skip=()) -> None:
    """Add ``--field-name`` (and older alias) flags for every field; default None = unset."""
    for f in fields():
        if f.name in skip:
            continue
        base, m = _base_type(f), f.metadata
        names = [f'--{f.name.replace("_", "-")}'] + ([m['flag']] if m['flag'] else [])
        kwargs = dict(default=None, dest=f.name, help=f'{m["doc"]} (default {f.default!r})'
                      if f.default is not dataclasses.MISSING else m['doc'])
        if base is tuple:
            kwargs.update(type=int, nargs='+', help=m['doc'] + ' (default 256 256)')
        else:
            kwargs['type'] = base
        parser.add_argument(*names, **kwargs)


def documented_yaml() -> str:
    """Return the documented config/dnce.yaml: every field with its default and help."""
    lines = ['# Training hyper-parameters, written by `python -m training.config --yaml` from',
             '# TrainConfig (training/config.py), the one source of every field, its help and',
             '# its range. `dnce train --config FILE` reads a file like this one; flags override',
             '# it; learner_node takes each field (but task, total_env_steps) as a parameter.']
    for f in fields():
        if not f.metadata['ros']:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        value = yaml.safe_dump({f.name: list(default) if isinstance(default, tuple)
                                else default}, default_flow_style=True).strip()[1:-1]
        lines.append('')
        lines.extend('# ' + line for line in textwrap.wrap(f.metadata['doc'], 88))
        lines.append(value)
    return '\n'.join(lines) + '\n'


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='python -m training.config',
                                     description='print the documented config/dnce.yaml')
    parser.add_argument('--yaml', action='store_true', required=True)
    parser.parse_args(argv)
    sys.stdout.write(documented_yaml())
    return 0


if __name__ == '__main__':
    sys.exit(main())
