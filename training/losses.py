"""Every algorithm's losses, one function each, written against the paper's equations."""
from __future__ import annotations

import torch
from torch.nn import functional as F


def dnce_critic_loss(own_bin_logits: torch.Tensor) -> torch.Tensor:
    """
    Binary NCE per bin (Eq. 3, with the catch-all of Eq. 10).

    ``own_bin_logits[i, j] = logits[i, j, H_i]`` where ``logits`` is the (B, B, h) classifier
    of Alg. 2, goal ``j`` is the relabelled future state of row ``j`` and ``H_i`` is the bin of
    row ``i``'s own offset. Row ``i`` is the positive for its bin ``H_i``; the other rows'
    goals are draws from the goal marginal p(g) and are its negatives for that same bin. The
    negative term is averaged over the B-1 negatives so that the two expectations of Eq. 3
    carry equal weight, which makes the Bayes optimum exactly Eq. 4 / Eq. 11:
    exp(logit) = p(s_{t+H} = g | s, a) / p(g), with no (B-1) factor.
    """
    batch = own_bin_logits.shape[0]
    positive = F.softplus(-own_bin_logits.diagonal())  # -log C
    off_diagonal = 1.0 - torch.eye(batch, dtype=own_bin_logits.dtype,
                                   device=own_bin_logits.device)
    negative = (F.softplus(own_bin_logits) * off_diagonal).sum(1) / (batch - 1)  # -log(1-C)
    return (positive + negative).mean()


def goal_conditioned_actor_loss(log_q: torch.Tensor, log_prob: torch.Tensor,
                                alpha: float | torch.Tensor) -> torch.Tensor:
    """
    SAC actor loss on the aggregated critic: E[alpha log pi - log Q].

    The paper's Alg. 1 maximises Q (Eq. 12) itself; we maximise log Q, which has the same
    maximiser for every (s, g), does not let easy goals with huge Q dominate the batch, and
    for h = 1 is exactly the contrastive NCE actor loss (alpha log pi - logit).
    """
    return (alpha * log_prob - log_q).mean()

