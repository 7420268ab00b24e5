"""
Goal-conditioned policy inference, without ROS: what policy_node wraps.

At batch size one a numpy forward pass of the actor MLP is several times faster than eager
torch, so on the CPU the actor's weights are pulled out of the safetensors checkpoint and run
in numpy; ``device='cuda'`` runs the torch actor instead.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from sim_bridge.tasks import TaskSpec
from training import checkpoint as ckpt


def default_checkpoint(task: str) -> Path:
    """Return the path of the checkpoint shipped with the package for ``task``."""
    return Path(str(resources.files('dnce_ros') / 'checkpoints' / f'{task}.safetensors'))


class NumpyActor:
    """The tanh-Gaussian actor's forward pass in numpy (float32)."""

    def __init__(self, weights: dict[str, np.ndarray]):
        layers = sorted({int(k.split('.')[2]) for k in weights if k.startswith('actor.torso.')})
        self.hidden = [(weights[f'actor.torso.{i}.weight'].T.copy(),
                        weights[f'actor.torso.{i}.bias'].copy()) for i in layers]
        self.mean = (weights['actor.mean.weight'].T.copy(), weights['actor.mean.bias'].copy())
        self.log_std = (weights['actor.log_std.weight'].T.copy(),
                        weights['actor.log_std.bias'].copy())
        self.obs_dim = self.hidden[0][0].shape[0] if self.hidden else self.mean[0].shape[0]
        self.action_dim = self.mean[0].shape[1]

    def __call__(self, obs: np.ndarray, deterministic: bool = True,
                 rng: np.random.Generator | None = None) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        for w, b in self.hidden:
            x = np.maximum(x @ w + b, 0.0)
        mean = x @ self.mean[0] + self.mean[1]
        if deterministic:
            return np.tanh(mean)
        log_std = np.clip(x @ self.log_std[0] + self.log_std[1], -5.0, 2.0)
        rng = rng or np.random.default_rng()
        return np.tanh(mean + np.exp(log_std) * rng.standard_normal(mean.shape))


class TorchActor:
    """The same actor in torch, for GPUs."""

    def __init__(self, tensors, obs_dim: int, action_dim: int, hidden, device: str):
        import torch
        from training.networks import TanhGaussianActor
        self.torch, self.device = torch, torch.device(device)
        self.net = TanhGaussianActor(obs_dim, action_dim, tuple(hidden)).to(self.device)
        ckpt.load_into(tensors, {'actor': self.net})
        self.obs_dim, self.action_dim = obs_dim, action_dim

    def __call__(self, obs, deterministic: bool = True, rng=None):
        with self.torch.no_grad():
            x = self.torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
            action = self.net.mode(x) if deterministic else self.net.sample(x)[0]
        return action.cpu().numpy()


def load_actor(path: str | Path, spec: TaskSpec, device: str = 'cpu'):
    """Load the actor of a checkpoint for ``spec``; CheckpointError says why it cannot."""
    tensors, meta = ckpt.read(path)
    if meta.get('task') not in (None, spec.name):
        raise ckpt.CheckpointError(
            f'checkpoint {path} was trained on task {meta["task"]!r}, not {spec.name!r}')
    if 'actor.mean.weight' not in tensors:
        raise ckpt.CheckpointError(f'checkpoint {path} holds no actor (actor.* tensors)')
    if device == 'auto':
        import torch
        device = 'cuda' if torch.cuda.is_available() else 'cpu'
    if device == 'cpu':
        actor = NumpyActor({k: v.numpy() for k, v in tensors.items() if k.startswith('actor.')})
    else:
        hidden = meta.get('config', {}).get('hidden', [256, 256])
        actor = TorchActor(tensors, spec.obs_dim, spec.action_dim, hidden, device)
    if (actor.obs_dim, actor.action_dim) != (spec.obs_dim, spec.action_dim):
        raise ckpt.CheckpointError(
            f'checkpoint {path} has an actor for obs/action sizes {actor.obs_dim}/'
            f'{actor.action_dim}, task {spec.name} needs {spec.obs_dim}/{spec.action_dim}')
    return actor


class GoalReachingPolicy:
    """Holds the current goal and answers states with actions."""

    def __init__(self, spec: TaskSpec, actor, deterministic: bool = True, seed: int = 0):
        self.spec, self.actor, self.deterministic = spec, actor, deterministic
        self.rng = np.random.default_rng(seed)
        self.goal: np.ndarray | None = None
        self.goal_position: np.ndarray | None = None

    def set_goal_position(self, position) -> None:
        """Accept a goal, or raise ValueError (non-finite, outside the goal space)."""
        problem = self.spec.goal_position_problem(position)
        if problem:
            raise ValueError(problem)
        self.goal_position = np.asarray(position, dtype=np.float64).copy()
        self.goal = self.spec.goal_from_position(position)

    def act(self, state: np.ndarray) -> np.ndarray:
        if self.goal is None:
            raise RuntimeError('no goal yet')
        obs = np.concatenate([state, self.goal])[None]
        return self.actor(obs, self.deterministic, self.rng)[0]
