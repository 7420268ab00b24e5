"""dnce campaign: each run's standing, a command that really continues it, damaged runs."""
import json
import shlex

import pytest

from dnce_ros.cli.main import main
from training import checkpoint
from training.config import TrainConfig
from training.trainer import train

TINY = dict(task='fetch_reach', total_env_steps=300, min_replay=200, eval_every=200,
            eval_episodes=1, num_envs=2, batch_size=16, hidden=(32, 32), repr_dim=8, bins=5,
            replay_capacity=5000)


def test_a_run_is_listed_with_a_command_that_continues_it(tmp_path, capsys):
    run_dir = tmp_path / 'campaign' / 'reach'
    train(TrainConfig(**TINY), run_dir, progress=False)
    assert main(['campaign', '--json', str(tmp_path / 'campaign')]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row['task'] == 'fetch_reach' and row['env_steps'] == 300 and row['replay']
    assert row['last_eval'] == {'env_steps': 300, 'success': row['last_eval']['success']}
    words = shlex.split(row['continue'])
    assert words[:2] == ['dnce', 'train'] and '--resume' in words
    assert ' '.join(words).count('--hidden 32 32') == 1 and '--bins' in words
    # The printed command, with a longer budget, resumes this run where it stands.
    at = words.index('--steps')
    words[at + 1] = '400'
    assert main(words[1:] + ['--quiet']) == 0
    _, meta = checkpoint.read(run_dir / 'checkpoint.safetensors')
    assert meta['counters']['env_steps'] == 400 and meta['config']['hidden'] == [32, 32]


def test_a_committed_resume_point_is_continued_from_a_copy(tmp_path):
    from dnce_ros.cli.campaign import continue_command
    command = continue_command(tmp_path / 'campaign_push', {**TrainConfig().to_dict(),
                                                            'task': 'fetch_push'})
    assert f'cp -r {tmp_path / "campaign_push"} runs/campaign/push' in command
    assert command.endswith('--resume --out runs/campaign/push')


def test_a_damaged_run_is_reported_by_path_and_the_others_still_listed(tmp_path, capsys):
    good = tmp_path / 'good'
    train(TrainConfig(**{**TINY, 'total_env_steps': 200}), good, progress=False)
    bad = tmp_path / 'bad'
    bad.mkdir()
    (bad / 'checkpoint.safetensors').write_bytes(b'\x00not a checkpoint')
    assert main(['campaign', str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert f'{bad / "checkpoint.safetensors"}: unreadable' in out
    assert f'{good}: fetch_reach dnce seed 0, 200 / 200 env steps' in out


def test_no_runs_is_said_not_raised(tmp_path, capsys):
    assert main(['campaign', str(tmp_path)]) == 0
    assert 'no campaign runs under' in capsys.readouterr().out


def test_a_resume_that_changes_what_the_networks_learn_is_refused_naming_the_field(tmp_path):
    from training.checkpoint import CheckpointError
    train(TrainConfig(**{**TINY, 'total_env_steps': 200}), tmp_path, progress=False)
    changed = TrainConfig(**{**TINY, 'total_env_steps': 300, 'batch_size': 32,
                             'learning_rate': 1e-3})
    with pytest.raises(CheckpointError, match=r"batch_size=16, learning_rate=0\.0003; this "
                       r"resume asks for batch_size=32, learning_rate=0\.001.*may change only "
                       r"total_env_steps"):
        train(changed, tmp_path, resume=True, progress=False)
    # The budget, the update-to-data ratio and how the update runs may change.
    allowed = TrainConfig(**{**TINY, 'total_env_steps': 300, 'updates_per_env_step': 0.5,
                             'metrics_every': 1, 'collect': 'parallel', 'eval_episodes': 2})
    assert train(allowed, tmp_path, resume=True, progress=False)['env_steps'] == 300


def test_the_cli_refuses_such_a_resume_with_exit_2_and_no_traceback(tmp_path, capsys):
    train(TrainConfig(**{**TINY, 'total_env_steps': 200}), tmp_path, progress=False)
    code = main(['train', '--task', 'fetch_reach', '--steps', '300', '--min-replay', '200',
                 '--num-envs', '2', '--batch-size', '16', '--hidden', '64', '64', '--repr-dim',
                 '8', '--bins', '5', '--replay-capacity', '5000', '--eval-every', '200',
                 '--eval-episodes', '1', '--quiet', '--resume', '--out', str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and 'hidden=[32, 32]; this resume asks for hidden=[64, 64]' in err
