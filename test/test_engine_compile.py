"""The compiled update: eager's values, no recompile after warm-up, eager when it fails."""
import warnings

import numpy as np
import pytest
import torch

from sim_bridge.tasks import get_spec
from training import engine_checks
from training.agent import Agent
from training.config import TrainConfig
from training.engine import Engine

SPEC = get_spec('fetch_reach')

pytestmark = pytest.mark.usefixtures('one_torch_thread')


def _agent(algo='dnce'):
    torch.manual_seed(0)
    config = TrainConfig(algo=algo, bins=5, batch_size=32, hidden=(32, 32), repr_dim=8,
                         learning_rate=1e-3,
                         consistency_weight=1.0 if algo == 'dnce_tc' else None)
    config.validate()
    return Agent(SPEC, config, torch.device('cpu'), torch.Generator().manual_seed(0))


def _batches(agent, count):
    from test_algorithms import random_walk_replay
    rng = np.random.default_rng(0)
    replay = random_walk_replay(SPEC, episodes=60)
    return [agent.sample_batch(replay, rng) for _ in range(count)]


@pytest.mark.parametrize('algo', ['dnce', 'dnce_tc'])
def test_the_compiled_update_equals_eager_and_compiles_once(algo):
    torch._dynamo.reset()
    eager, compiled = _agent(algo), _agent(algo)
    Engine([eager], 'fp32', own_bin='dense')
    engine = Engine([compiled], 'fp32', compile=True)
    batches = _batches(eager, 6)
    for batch in batches[:2]:  # warm-up: the first update compiles both losses
        expected, got = eager.update(batch), compiled.update(batch)
    graphs = torch._dynamo.utils.counters['stats']['unique_graphs']
    assert graphs >= 2, 'nothing was compiled'
    for batch in batches[2:]:  # other batches, other bins: the same static shapes
        expected, got = eager.update(batch), compiled.update(batch)
    assert torch._dynamo.utils.counters['stats']['unique_graphs'] == graphs, 'recompiled'
    assert engine.compiled and engine.own_bin == 'dense'
    for key in expected:
        assert got[key] == pytest.approx(expected[key], rel=1e-4, abs=1e-5), key
    for a, b in zip(eager.critic.parameters(), compiled.critic.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_a_compile_failure_warns_once_naming_the_cause_and_trains_eagerly(monkeypatch):
    def broken(fn, **_):
        def call(*args):
            raise RuntimeError('inductor: no C++ compiler found')
        return call

    monkeypatch.setattr(torch, 'compile', broken)
    agent = _agent()
    Engine([agent], 'fp32', compile=True)
    batches = _batches(agent, 3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        metrics = [agent.update(b) for b in batches]
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and 'no C++ compiler found' in messages[0], messages
    assert 'eager' in messages[0] and not agent.engine.compiled
    assert all(np.isfinite(m['critic_loss']) for m in metrics)
    assert agent.updates == 3


def test_compile_settings_resolve_and_bad_ones_are_refused():
    assert not engine_checks.resolve_compile('auto', torch.device('cpu'))
    assert engine_checks.resolve_compile('auto', torch.device('cuda'))
    assert engine_checks.resolve_compile('on', torch.device('cpu'))
    assert not engine_checks.resolve_compile('off', torch.device('cuda'))
    with pytest.raises(ValueError, match='compile must be one of auto, on, off'):
        engine_checks.resolve_compile('yes', torch.device('cpu'))
    with pytest.raises(ValueError, match='compile must be one of auto, on, off'):
        TrainConfig(compile='yes').validate()
