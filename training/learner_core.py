"""
The learner without ROS: episodes in, updates at an update-to-data ratio, checkpoints out.

``learner_node`` (live topics and bags) and ``dnce train --bag`` both drive a ``LearnerCore``.
It keeps the layout of ``dnce train``: ``checkpoint.safetensors`` (networks, optimizers,
counters and RNG state: enough to resume), ``replay.npz`` and ``progress.csv`` (the same
columns), plus ``actor.safetensors``, the actor alone, which is what policy nodes load. Every
file is written under a temporary name and renamed, so a reader, or a restart after SIGKILL,
only ever sees a complete file.

Updates: after ``min_replay`` transitions, ``updates_per_env_step`` updates per transition
ingested (``target_updates``), the ratio of ``dnce train``.
"""
from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from sim_bridge import tasks
from training import checkpoint
from training.agent import Agent, pick_device
from training.config import TrainConfig
from training.replay import EpisodeReplay
from training.trainer import CSV_FIELDS  # the columns of dnce train's progress.csv

CHECKPOINT = 'checkpoint.safetensors'
ACTOR = 'actor.safetensors'
REPLAY = 'replay.npz'
PROGRESS = 'progress.csv'


class NonFiniteLoss(RuntimeError):
    pass


def make_agent(spec, config: TrainConfig, device):
    """Build the agent of ``config.algo`` (through the trainer's factory when there is one)."""
    from training import agent as agent_module
    factory = getattr(agent_module, 'make_agent', None)
    return factory(spec, config, device) if factory is not None else Agent(spec, config, device)


class LearnerCore:
    """Replay + agent + counters, with atomic checkpoints and resume."""

    def __init__(self, config: TrainConfig, out_dir: str | Path, device: str | None = None,
                 resume: bool = True, save_replay: bool = True, torch_threads: int = 0,
                 log=print):
        if torch_threads > 0:
            torch.set_num_threads(torch_threads)
        self.config, self.out_dir, self.log = config, Path(out_dir), log
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.save_replay = save_replay
        self.spec = tasks.get_spec(config.task)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.agent = make_agent(self.spec, config, pick_device(device))
        self.replay = EpisodeReplay(self.spec.state_dim, self.spec.action_dim,
                                    config.replay_capacity)
        self.counters = {'env_steps': 0, 'updates': 0, 'wall_s': 0.0, 'episodes': 0}
        self.rows: list[dict] = []
        self.metrics: dict[str, float] = {}
        self.resumed_from: dict | None = None
        self._clock: float | None = None
        self._eval_env = None
        if resume and (self.out_dir / CHECKPOINT).exists():
            self._resume()
        self.agent.updates = self.counters['updates']
        every = max(int(config.eval_every), 1)
        self.next_eval = (self.counters['env_steps'] // every + 1) * every

    # -- data -----------------------------------------------------------------------------
    def start_clock(self) -> None:
        """Start the wall clock (at the first data); resumed runs continue their time."""
        if self._clock is None:
            self._clock = time.perf_counter() - self.counters['wall_s']

    def wall_s(self) -> float:
        return 0.0 if self._clock is None else time.perf_counter() - self._clock

    def add_episode(self, states: np.ndarray, actions: np.ndarray) -> None:
        self.start_clock()
        self.replay.add_episode(np.asarray(states, dtype=np.float32),
                                np.asarray(actions, dtype=np.float32))
        self.counters['env_steps'] += len(actions)
        self.counters['episodes'] += 1

    @property
    def env_steps(self) -> int:
        return self.counters['env_steps']

    @property
    def updates(self) -> int:
        return self.agent.updates

    @property
    def target_updates(self) -> int:
        """Return the updates owed: ``updates_per_env_step`` per transition beyond min_replay."""
        if self.replay.num_transitions < self.config.min_replay:
            return 0
        beyond = self.counters['env_steps'] - self.config.min_replay
        return int(math.floor(self.config.updates_per_env_step * max(beyond, 0) + 1e-9))

    @property
    def pending_updates(self) -> int:
        return max(self.target_updates - self.agent.updates, 0)

    # -- learning -------------------------------------------------------------------------
    def sample_batch(self) -> dict[str, np.ndarray]:
        sampler = getattr(self.agent, 'sample_batch', None)
        if sampler is not None:
            return sampler(self.replay, self.rng)
        return self.replay.sample(self.config.batch_size, self.config.gamma, self.rng)

    def update(self) -> dict[str, float]:
        metrics = self.agent.update(self.sample_batch())
        if not all(math.isfinite(v) for v in metrics.values()):
            raise NonFiniteLoss(f'non-finite loss at update {self.agent.updates}: {metrics}; '
                                f'the last finite checkpoint is kept in '
                                f'{self.out_dir / CHECKPOINT}')
        self.metrics = metrics
        self.counters['updates'] = self.agent.updates
        return metrics

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return self.agent.act(obs, deterministic)

    # -- files ----------------------------------------------------------------------------
    def _metadata(self) -> dict:
        self.counters['updates'] = self.agent.updates
        if self._clock is not None:
            self.counters['wall_s'] = round(self.wall_s(), 3)
        return {'config': self.config.to_dict(), 'task': self.spec.name,
                'counters': dict(self.counters)}

    def save_actor(self) -> Path:
        """Write the actor alone (what policy_node loads), atomically; return its path."""
        path = self.out_dir / ACTOR
        checkpoint.save(path, {'actor': self.agent.actor}, {}, self._metadata())
        return path.resolve()

    def save_checkpoint(self) -> Path:
        """Write replay then networks + optimizers + counters, each atomically."""
        meta = self._metadata()
        meta.update(rng=self.rng.bit_generator.state, torch_rng=torch.get_rng_state().tolist(),
                    replay_transitions=self.replay.num_transitions)
        if self.save_replay:
            tmp = self.out_dir / 'replay.tmp.npz'
            np.savez(tmp, **self.replay.state_dict())
            with open(tmp, 'rb') as f:
                os.fsync(f.fileno())
            os.replace(tmp, self.out_dir / REPLAY)
        path = self.out_dir / CHECKPOINT
        checkpoint.save(path, self._modules(), self._optimizers(), meta)
        return path

    def _modules(self) -> dict:
        extra = getattr(self.agent, 'extra_modules', dict)()
        return {'actor': self.agent.actor, 'critic': self.agent.critic, **extra}

    def _optimizers(self) -> dict:
        extra = getattr(self.agent, 'extra_optimizers', dict)()
        return {'actor': self.agent.actor_optimizer, 'critic': self.agent.critic_optimizer,
                **extra}

    def _resume(self) -> None:
        path = self.out_dir / CHECKPOINT
        tensors, meta = checkpoint.read(path)
        if meta.get('task') not in (None, self.spec.name):
            raise checkpoint.CheckpointError(
                f'{path} was trained on task {meta["task"]!r}, not {self.spec.name!r}')
        checkpoint.load_into(tensors, self._modules(), self._optimizers())
        self.counters.update(meta.get('counters', {}))
        if 'rng' in meta:
            self.rng.bit_generator.state = meta['rng']
        if 'torch_rng' in meta:
            torch.set_rng_state(torch.tensor(meta['torch_rng'], dtype=torch.uint8))
        replay_path = self.out_dir / REPLAY
        if replay_path.exists():
            try:
                with np.load(replay_path, allow_pickle=False) as saved:
                    self.replay.load_state_dict(saved)
            except (OSError, ValueError, KeyError) as exc:
                self.log(f'replay {replay_path} not loaded ({exc}); continuing with an empty '
                         f'replay')
        progress = self.out_dir / PROGRESS
        if progress.exists():
            with open(progress) as f:
                self.rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        self.resumed_from = {'path': str(path), **self.counters,
                             'replay_transitions': self.replay.num_transitions}

    # -- evaluation -----------------------------------------------------------------------
    def due_for_eval(self) -> bool:
        return self.config.eval_every > 0 and self.counters['env_steps'] >= self.next_eval

    def evaluate(self) -> dict:
        """Evaluate the policy mode as ``dnce train`` does; append a row to progress.csv."""
        from training.evaluation import evaluate
        every = max(int(self.config.eval_every), 1)
        self.next_eval = (self.counters['env_steps'] // every + 1) * every
        if self._eval_env is None:
            self._eval_env = tasks.make(self.config.task)
        result = evaluate(self._eval_env, lambda o: self.agent.act(o, deterministic=True),
                          self.config.eval_episodes, seed=10_000_019 + self.config.seed)
        row = {'env_steps': self.counters['env_steps'], 'updates': self.agent.updates,
               'wall_s': round(self.wall_s(), 1), 'eval_success': result['success'],
               'eval_steps_to_goal': result['steps_to_goal'],
               'eval_final_distance': result['final_distance'],
               **{k: self.metrics.get(k, float('nan')) for k in CSV_FIELDS[6:]}}
        self.rows.append(row)
        tmp = self.out_dir / (PROGRESS + '.tmp')
        with open(tmp, 'w', newline='') as f:
            writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.out_dir / PROGRESS)
        return row
