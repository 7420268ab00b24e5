"""
Quantities derived from a distributional critic, as the paper defines them.

Bins are 0-based here: bin ``k < h-1`` is "reached exactly ``k+1`` steps later" and bin ``h-1``
is the catch-all "``h`` or more steps later" (Eq. 10-11).
"""
from __future__ import annotations

import torch


def bin_of_offset(offset: torch.Tensor, bins: int) -> torch.Tensor:
    """Bin index of a future offset ``dt >= 1``; every ``dt >= h`` lands in the catch-all."""
    return offset.clamp(max=bins) - 1


def horizon_prior(bins: int, gamma: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """
    P(H = k) for H ~ Geom(gamma) on {1, 2, ...}, the last bin holding P(H >= h).

    These are also the weights of Eq. 12: (1-gamma) gamma^(k-1) for k < h and gamma^(h-1)
    for the catch-all. They sum to one.
    """
    k = torch.arange(bins, dtype=torch.float64, device=device)
    prior = (1 - gamma) * gamma ** k
    prior[-1] = gamma ** (bins - 1)
    return prior.to(dtype)


def ratios(logits: torch.Tensor) -> torch.Tensor:
    """Eq. 4: w = C / (1 - C), which for a sigmoid classifier is exp(logit)."""
    return logits.exp()


def log_q(logits: torch.Tensor, gamma: float) -> torch.Tensor:
    """Return log of Eq. 12, Q = sum_k P(H=k) w_k, over the last (bin) axis; stable for large logits."""
    log_prior = horizon_prior(logits.shape[-1], gamma, logits.dtype, logits.device).log()
    return torch.logsumexp(logits + log_prior, dim=-1)


def q_value(logits: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. 12: p(s+ = g | s, a) / p(g), the discounted occupancy ratio (= contrastive NCE)."""
    return log_q(logits, gamma).exp()


def distance_distribution(logits: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. 6: P(H = k | s, a, g), the critic's bins normalised by Bayes' rule."""
    log_prior = horizon_prior(logits.shape[-1], gamma, logits.dtype, logits.device).log()
    return torch.softmax(logits + log_prior, dim=-1)


def expected_distance(logits: torch.Tensor, gamma: float) -> torch.Tensor:
    """Mean of Eq. 6 in steps, counting the catch-all bin as h steps (a lower bound)."""
    steps = torch.arange(1, logits.shape[-1] + 1, dtype=logits.dtype, device=logits.device)
    return (distance_distribution(logits, gamma) * steps).sum(-1)
