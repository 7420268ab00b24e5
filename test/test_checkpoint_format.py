"""Checkpoint format version and provenance: what is written, and what is refused and why."""
import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.numpy import save_file

from dnce_ros.control.policy import default_checkpoint, load_actor
from sim_bridge.tasks import get_spec
from training import checkpoint
from training.config import TrainConfig
from training.networks import TanhGaussianActor
from training.trainer import train

SPEC = get_spec('fetch_reach')
DATA = Path(__file__).parent / 'data'


def _save_actor(path, task='fetch_reach'):
    spec = get_spec(task)
    actor = TanhGaussianActor(spec.obs_dim, spec.action_dim, (8,))
    checkpoint.save(path, {'actor': actor}, {}, {'task': task, 'config': {'hidden': [8]}})


def test_every_save_records_format_package_and_layout(tmp_path):
    _save_actor(tmp_path / 'a.safetensors')
    _, meta = checkpoint.read_numpy(tmp_path / 'a.safetensors')
    assert meta['format'] == checkpoint.FORMAT_VERSION
    assert set(meta['package']) == {'version', 'commit'} and meta['package']['version']
    assert meta['layout']['state_labels'] == list(SPEC.state_labels)
    assert meta['layout']['hash'] == checkpoint.layout_of(SPEC)['hash']


def test_the_layout_hash_changes_with_any_label():
    renamed = dataclasses.replace(SPEC, state_labels=SPEC.state_labels[::-1])
    assert checkpoint.layout_of(renamed)['hash'] != checkpoint.layout_of(SPEC)['hash']


def test_the_shipped_format_1_checkpoint_still_loads():
    _, meta = checkpoint.read_numpy(default_checkpoint('fetch_reach'))
    assert 'format' not in meta  # written before provenance existed
    actor = load_actor(default_checkpoint('fetch_reach'), SPEC)
    assert actor.obs_dim == SPEC.obs_dim


def _rewrite(src, dst, **changes):
    tensors, meta = checkpoint.read_numpy(src)
    meta.update(changes)
    save_file(tensors, str(dst), metadata={k: json.dumps(v) for k, v in meta.items()})


def test_a_newer_format_is_refused_saying_to_upgrade(tmp_path):
    _save_actor(tmp_path / 'a.safetensors')
    _rewrite(tmp_path / 'a.safetensors', tmp_path / 'b.safetensors', format=99)
    with pytest.raises(checkpoint.CheckpointError, match='format 99.*upgrade dnce_ros'):
        load_actor(tmp_path / 'b.safetensors', SPEC)


def test_another_layout_is_refused_naming_the_field_that_differs(tmp_path):
    _save_actor(tmp_path / 'a.safetensors')
    layout = checkpoint.layout_of(SPEC)
    layout['state_labels'] = ['x'] * len(layout['state_labels'])
    layout['hash'] = 'other'
    _rewrite(tmp_path / 'a.safetensors', tmp_path / 'b.safetensors', layout=layout)
    with pytest.raises(checkpoint.CheckpointError,
                       match='another fetch_reach layout: state_labels differ.*dnce train'):
        load_actor(tmp_path / 'b.safetensors', SPEC)
    # Goals relabelled otherwise (the push tasks before 2026-12-15): the critic's meaning.
    layout = checkpoint.layout_of(SPEC)
    layout['relabel_indices'] = [0, 1]
    layout['hash'] = 'other'
    _rewrite(tmp_path / 'a.safetensors', tmp_path / 'c.safetensors', layout=layout)
    with pytest.raises(checkpoint.CheckpointError,
                       match=r'relabel_indices differ \(checkpoint \[\[0, 1\]\], task '
                             r'\[\[0, 1, 2\]\]\); its critic learned goals relabelled'):
        load_actor(tmp_path / 'c.safetensors', SPEC)


def test_another_task_is_refused_by_name_with_the_command_that_trains_one(tmp_path):
    _save_actor(tmp_path / 'push.safetensors', task='fetch_push')
    with pytest.raises(checkpoint.CheckpointError,
                       match="trained on task 'fetch_push'.*dnce train --task fetch_reach"):
        load_actor(tmp_path / 'push.safetensors', SPEC)


@pytest.mark.parametrize('run', ['landed_main_dnce_tc', 'landed_main_cnce'])
def test_a_checkpoint_of_the_two_copy_update_resumes_as_it_did_there(tmp_path, run):
    """
    Resume a checkpoint written before the update was written once, as that code did.

    Commit 1357421 (the update still in agent.py and seed_batch.py) wrote it at 240 env
    steps, with its replay; ``resumed_to_360`` is what that commit's resume to 360 wrote.

    The engine loads the networks and Adam moments, and 162 updates later lands on that
    commit's weights up to float rounding (fused vs unfused Adam, another summation order).
    """
    shutil.copytree(DATA / run, tmp_path / 'run')
    meta_config = checkpoint.read(tmp_path / 'run' / 'checkpoint.safetensors')[1]['config']
    config = TrainConfig(**{**meta_config, 'total_env_steps': 360})
    train(config, tmp_path / 'run', resume=True, progress=False)
    mine = checkpoint.read(tmp_path / 'run' / 'checkpoint.safetensors')[0]
    theirs = checkpoint.read(DATA / run / 'resumed_to_360.safetensors')[0]
    assert mine.keys() == theirs.keys()
    moved = 0.0
    for key in theirs:
        torch.testing.assert_close(mine[key], theirs[key], rtol=1e-5, atol=1e-6, msg=key)
        if key.startswith('critic.'):
            before = checkpoint.read(DATA / run / 'checkpoint.safetensors')[0][key]
            moved = max(moved, (theirs[key] - before).abs().max().item())
    assert moved > 1e-2  # the tolerance is far below what the 162 updates changed
