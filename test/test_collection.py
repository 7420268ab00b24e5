"""dnce train --collect parallel: the update-to-data ratio held, resume, failures, refusals."""
import csv

import pytest

from training.config import TrainConfig
from training.trainer import _SeedRun, train, train_seeds

TINY = dict(task='fetch_reach', total_env_steps=400, min_replay=200, eval_every=200,
            eval_episodes=1, num_envs=2, batch_size=16, hidden=(32, 32), repr_dim=8, bins=5,
            replay_capacity=5000, collect='parallel')


@pytest.mark.parametrize('ratio', [1.0, 0.5])
def test_parallel_collection_holds_the_update_to_data_ratio_and_resumes(tmp_path, ratio):
    config = TrainConfig(**{**TINY, 'updates_per_env_step': ratio})
    summary = train(config, tmp_path, progress=False)
    assert summary['env_steps'] == 400
    # As the synchronous loop: updates are owed from the collect (2 envs) that brought the
    # replay to min_replay (200 steps), so 202 at ratio 1, 101 at 0.5; the collector halts at
    # each evaluation's step (200), so the learner sees the replay fill on that very step.
    assert summary['updates'] == int(ratio * (400 - 200 + 2))
    rows = list(csv.DictReader(open(tmp_path / 'progress.csv')))
    assert [int(r['env_steps']) for r in rows] == [200, 400]
    assert [int(r['updates']) for r in rows] == [int(ratio * 2), summary['updates']]

    resumed = train(TrainConfig(**{**TINY, 'updates_per_env_step': ratio,
                                   'total_env_steps': 600}), tmp_path, resume=True,
                    progress=False)
    # Resumed with a full replay, every step is owed its updates at once.
    assert resumed['env_steps'] == 600
    assert resumed['updates'] == summary['updates'] + int(ratio * 200)


def test_a_failing_collector_stops_training_with_its_error(tmp_path, monkeypatch):
    calls = []

    def broken(self, act=None, emit=None):
        calls.append(1)
        if len(calls) > 3:
            raise OSError('the MuJoCo model went away')
        return original(self, act, emit)

    original = _SeedRun.collect
    monkeypatch.setattr(_SeedRun, 'collect', broken)
    with pytest.raises(RuntimeError, match='collector thread failed.*MuJoCo model went away'):
        train(TrainConfig(**TINY), tmp_path, progress=False)


def test_parallel_collection_of_several_runs_is_refused_naming_the_way_out(tmp_path):
    with pytest.raises(ValueError, match='one run per process .2 given.*collect=sync'):
        train_seeds(TrainConfig(**TINY), [0, 1], tmp_path, progress=False)
    with pytest.raises(ValueError, match='valid values: sync, parallel|must be one of'):
        TrainConfig(**{**TINY, 'collect': 'async'}).validate()
