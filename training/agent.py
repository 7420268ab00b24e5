"""
Distributional NCE actor-critic: one gradient step on the critic, then one on the actor.

Read top to bottom: ``update`` relabels a batch, applies the per-bin binary NCE loss (Eq. 3)
to the critic, then trains the SAC actor on log Q (Eq. 12) with half of its goals swapped for
goals of other rows ("random goals", Table 1).
"""
from __future__ import annotations

import numpy as np
import torch

from sim_bridge.tasks import TaskSpec
from training import losses, quantities
from training.config import TrainConfig
from training.networks import DistributionalCritic, TanhGaussianActor


def pick_device(name: str | None = None) -> torch.device:
    if name in (None, '', 'auto'):
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    device = torch.device(name)
    if device.type == 'cuda' and not torch.cuda.is_available():
        raise ValueError(f'device {name!r} requested but CUDA is not available')
    return device


class Agent:
    def __init__(self, spec: TaskSpec, config: TrainConfig, device: torch.device):
        self.spec, self.config, self.device = spec, config, device
        self.actor = TanhGaussianActor(spec.obs_dim, spec.action_dim, config.hidden).to(device)
        self.critic = DistributionalCritic(spec.state_dim, spec.action_dim, spec.state_dim,
                                           config.bins, config.repr_dim, config.hidden).to(device)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(),
                                                lr=config.learning_rate, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(),
                                                 lr=config.learning_rate, fused=True)
        self.updates = 0

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        with torch.no_grad():
            obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
            action = self.actor.mode(obs_t) if deterministic else self.actor.sample(obs_t)[0]
        return action.cpu().numpy()

    def to_tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for key, value in batch.items():
            dtype = torch.float32 if value.dtype.kind == 'f' else None
            out[key] = torch.as_tensor(value, dtype=dtype, device=self.device)
        return out

    def relabel(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        batch = dict(batch)
        batch['goal'] = self.spec.goal_from_state(batch['future_state'])
        return batch

    def update(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        cfg = self.config
        b = self.to_tensors(self.relabel(batch))
        bins = quantities.bin_of_offset(b['offset'], cfg.bins)

        # Critic: binary NCE per bin on hindsight-relabelled goals (Alg. 1, Eq. 3).
        sa_repr, g_repr = self.critic.encode(b['state'], b['action'], b['goal'])
        own_bin = self.critic.own_bin_logits(sa_repr, g_repr, bins)
        critic_loss = losses.dnce_critic_loss(own_bin)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        # Actor: maximise log Q (Eq. 12) at its own actions; half the goals come from other rows.
        goal = b['goal']
        swap = torch.rand(goal.shape[0], device=self.device) < cfg.actor_random_goal_ratio
        goal = torch.where(swap[:, None], goal.roll(1, dims=0), goal)
        action, log_prob = self.actor.sample(torch.cat([b['state'], goal], dim=-1))
        self.critic.requires_grad_(False)
        diagonal = self.critic.diagonal_logits(*self.critic.encode(b['state'], action, goal))
        self.critic.requires_grad_(True)
        actor_loss = losses.goal_conditioned_actor_loss(
            quantities.log_q(diagonal, cfg.gamma), log_prob, cfg.alpha)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()

        self.updates += 1
        with torch.no_grad():
            accuracy = (own_bin.argmax(1) == torch.arange(len(bins), device=self.device))
        return {'critic_loss': critic_loss.item(), 'actor_loss': actor_loss.item(),
                'critic_accuracy': accuracy.float().mean().item(),
                'entropy': -log_prob.mean().item()}
