"""Training configuration: Table 1 of the paper as defaults, overridable from YAML and flags."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml


def default_config_path() -> Path:
    """Return config/dnce.yaml: beside the sources, or in the installed package's share."""
    here = Path(__file__).resolve().parent.parent / 'config' / 'dnce.yaml'
    if here.exists():
        return here
    from ament_index_python.packages import get_package_share_directory
    return Path(get_package_share_directory('dnce_ros')) / 'config' / 'dnce.yaml'


@dataclasses.dataclass
class TrainConfig:
    task: str = 'fetch_reach'
    algo: str = 'dnce'
    seed: int = 0
    total_env_steps: int = 100_000
    bins: int = 21
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    hidden: tuple[int, ...] = (256, 256)
    repr_dim: int = 64
    actor_random_goal_ratio: float = 0.5
    replay_capacity: int = 1_000_000
    min_replay: int = 10_000
    num_envs: int = 4
    updates_per_env_step: float = 1.0
    alpha: float = 0.0
    # None: 1.0 for the consistency algorithms (dnce_tc, dnce_tc1), 0.0 for the others.
    consistency_weight: float | None = None
    eval_every: int = 5000
    eval_episodes: int = 20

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
        if self.bins < 1:
            raise ValueError(f'bins must be >= 1, got {self.bins}')
        if self.batch_size < 2:
            raise ValueError(f'batch_size must be >= 2 (negatives come from other rows), '
                             f'got {self.batch_size}')
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f'gamma must be in (0, 1), got {self.gamma}')
        if not 0.0 <= self.actor_random_goal_ratio <= 1.0:
            raise ValueError('actor_random_goal_ratio must be in [0, 1]')
        if self.min_replay > self.replay_capacity:
            raise ValueError('min_replay cannot exceed replay_capacity')
        # Algorithm names and their requirements live in one registry.
        from training import algorithms
        algorithms.validate_config(self)

    def to_dict(self) -> dict:
        values = dataclasses.asdict(self)
        values['hidden'] = list(self.hidden)
        return values
