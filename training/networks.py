"""Critic and actor networks of the paper (App. E, Alg. 2)."""
from __future__ import annotations

import math

import torch
from torch import nn


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class DistributionalCritic(nn.Module):
    """
    Alg. 2: sa- and g-encoders whose per-bin inner products are the classifier logits.

    ``logits[i, j, k]`` is the logit that goal ``j`` is reached exactly ``k+1`` steps after
    ``(s_i, a_i)`` (the last bin: after ``h`` or more steps). ``bins=1`` is the contrastive NCE
    critic.
    """

    def __init__(self, state_dim: int, action_dim: int, goal_dim: int, bins: int,
                 repr_dim: int = 64, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.bins, self.repr_dim = bins, repr_dim
        self.sa_encoder = mlp(state_dim + action_dim, hidden, repr_dim * bins)
        self.g_encoder = mlp(goal_dim, hidden, repr_dim * bins)

    def encode(self, state, action, goal):
        """Representations (batch, h, repr_dim) of state-action pairs and of goals."""
        sa = self.sa_encoder(torch.cat([state, action], dim=-1))
        g = self.g_encoder(goal)
        return (sa.view(-1, self.bins, self.repr_dim), g.view(-1, self.bins, self.repr_dim))

    @staticmethod
    def pairwise_logits(sa_repr, g_repr):
        """All pairs (batch, batch, h): positives on the diagonal, negatives off it."""
        return torch.einsum('ikl,jkl->ijk', sa_repr, g_repr)

    @staticmethod
    def diagonal_logits(sa_repr, g_repr):
        """Only the matched pairs (batch, h): all the actor needs (Alg. 1 forms B x B x h)."""
        return (sa_repr * g_repr).sum(-1)

    @staticmethod
    def own_bin_logits(sa_repr, g_repr, bins):
        """
        ``pairwise_logits(sa, g)[i, j, bins[i]]`` for all i, j, as one dense matmul.

        Row i's representation is zeroed outside its own bin, so the flat (h * repr_dim) inner
        product with every goal picks exactly bin ``bins[i]``: the B x B x h tensor of Alg. 2
        is never formed, and the work is one GEMM instead of h small batched ones.
        """
        one_hot = torch.nn.functional.one_hot(bins, sa_repr.shape[1]).to(sa_repr.dtype)
        masked = (sa_repr * one_hot[:, :, None]).flatten(1)
        return masked @ g_repr.flatten(1).T

    def forward(self, state, action, goal):
        return self.pairwise_logits(*self.encode(state, action, goal))


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class TanhGaussianActor(nn.Module):
    """SAC policy pi(a | s, g): a Gaussian squashed by tanh into the [-1, 1] action box."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        self.torso = nn.Sequential(*layers)
        self.mean = nn.Linear(width, action_dim)
        self.log_std = nn.Linear(width, action_dim)

    def distribution(self, obs):
        features = self.torso(obs)
        log_std = self.log_std(features).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return self.mean(features), log_std

    def sample(self, obs):
        """Reparameterised action and its log-probability (with the tanh Jacobian)."""
        mean, log_std = self.distribution(obs)
        std = log_std.exp()
        pre_tanh = mean + std * torch.randn_like(mean)
        action = torch.tanh(pre_tanh)
        gauss_log_prob = (-0.5 * ((pre_tanh - mean) / std) ** 2 - log_std
                          - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log(1 - tanh(x)^2) written stably as 2 (log 2 - x - softplus(-2x)).
        log_det = (2 * (math.log(2) - pre_tanh - nn.functional.softplus(-2 * pre_tanh))).sum(-1)
        return action, gauss_log_prob - log_det

    def mode(self, obs):
        return torch.tanh(self.distribution(obs)[0])
