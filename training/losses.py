"""
Every algorithm's losses, one function each, written against the paper's equations.

Conventions: ``logits`` are sigmoid (or softmax) logits; a loss is a scalar mean over the
batch; nothing here samples or touches a network, so each loss can be checked by hand.
"""
from __future__ import annotations

import torch
from torch.nn import functional as F


def _off_diagonal(batch: int, like: torch.Tensor) -> torch.Tensor:
    return 1.0 - torch.eye(batch, dtype=like.dtype, device=like.device)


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

    Leading dimensions (seeds trained side by side, ``training.seed_batch``) give one loss
    each.
    """
    batch = own_bin_logits.shape[-1]
    positive = F.softplus(-own_bin_logits.diagonal(dim1=-2, dim2=-1))  # -log C
    negative = (F.softplus(own_bin_logits) * _off_diagonal(batch, own_bin_logits)).sum(-1)
    return (positive + negative / (batch - 1)).mean(-1)  # -log(1-C), averaged over negatives


def temporal_consistency_loss(logits: torch.Tensor, target_log_ratio: torch.Tensor,
                              valid: torch.Tensor) -> torch.Tensor:
    """
    Eq. 14 / 18 (and App. C.1's catch-all): BCE towards the future step's prediction.

    ``logits[i]`` is C(s_t, a_t, g_i)[H_i] (as a logit), ``target_log_ratio[i]`` the log of
    the ratio w that the consistency identity gives from step t+k
    (``quantities.consistency_target``). The ratio is turned into the classifier's
    probability C = w / (1 + w) = sigmoid(log w) and used as a soft label, under a stop-gradient.
    The mean runs over the ``valid`` rows (those with 1 <= k < H); none valid gives 0.
    """
    label = torch.sigmoid(target_log_ratio.detach())
    # -[C' log C + (1 - C') log(1 - C)], written with softplus for large |logit|.
    bce = label * F.softplus(-logits) + (1 - label) * F.softplus(logits)
    valid = valid.to(logits.dtype)
    return (bce * valid).sum() / valid.sum().clamp(min=1.0)


def cnce_critic_loss(logits: torch.Tensor) -> torch.Tensor:
    """
    Contrastive NCE, as the official contrastive RL code.

    Sigmoid BCE over the (B, B) logits with identity labels, averaged over all B^2 entries.

    Unlike ``dnce_critic_loss`` the negatives are not re-weighted, so the optimum is
    exp(logit) = p(s+ = g | s, a) / ((B-1) p(g)): a constant shift that the actor ignores.
    Leading dimensions (seeds side by side) give one loss each.
    """
    labels = torch.eye(logits.shape[-1], dtype=logits.dtype, device=logits.device)
    if logits.dim() == 2:
        return F.binary_cross_entropy_with_logits(logits, labels)
    return F.binary_cross_entropy_with_logits(logits, labels.expand_as(logits),
                                              reduction='none').mean((-2, -1))


def ensemble_critic_loss(pairwise_logits: torch.Tensor) -> torch.Tensor:
    """
    Last-layer ensemble (App. D.3): the contrastive NCE loss applied to every bin.

    ``pairwise_logits`` is the (B, B, h) tensor of Alg. 2. Every bin is trained to recognise
    the same relabelled goal, whatever its offset, so the h heads are an ensemble of
    contrastive NCE critics sharing all but the last layer.
    """
    labels = torch.eye(pairwise_logits.shape[0], dtype=pairwise_logits.dtype,
                       device=pairwise_logits.device)
    return F.binary_cross_entropy_with_logits(
        pairwise_logits, labels[:, :, None].expand_as(pairwise_logits))


def c_learning_critic_loss(positive_logits: torch.Tensor, negative_logits: torch.Tensor,
                           weight: torch.Tensor, gamma: float) -> torch.Tensor:
    """
    C-learning's TD classifier loss (Eysenbach et al. 2020; official contrastive RL code).

    ``positive_logits`` (B, twins): C(s_t, a_t, g = s_{t+1}), label 1 with weight (1 - gamma).
    ``negative_logits`` (B, twins): C(s_t, a_t, g) for a random goal g, label 0 with weight 1
    and label 1 with weight gamma * w, where ``weight`` w = C'/(1-C') (B,) comes from the
    target critic at (s_{t+1}, a_{t+1} ~ pi(.|s_{t+1}, g), g), clipped by the caller. The
    fixed point is C/(1-C) = p(s+ = g | s, a) / p(g) for the discounted occupancy.
    """
    positive = F.binary_cross_entropy_with_logits(
        positive_logits, torch.ones_like(positive_logits), reduction='none')
    negative_as_positive = F.binary_cross_entropy_with_logits(
        negative_logits, torch.ones_like(negative_logits), reduction='none')
    negative = F.binary_cross_entropy_with_logits(
        negative_logits, torch.zeros_like(negative_logits), reduction='none')
    loss = ((1 - gamma) * positive + gamma * weight.detach()[:, None] * negative_as_positive
            + negative)
    return loss.mean()


def mc_regression_loss(predicted_steps: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Monte Carlo distance regression (Sec. 4, Eq. 1): squared error to the observed steps."""
    return F.mse_loss(predicted_steps, offset.to(predicted_steps.dtype))


def distance_classifier_loss(logits: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Sec. 4.3: categorical cross-entropy of the (B, h) softmax over bins at the true bin."""
    return F.cross_entropy(logits, bins)


def goal_conditioned_actor_loss(score: torch.Tensor, log_prob: torch.Tensor,
                                alpha: float | torch.Tensor) -> torch.Tensor:
    """
    SAC actor loss on the critic's score of the actor's action: E[alpha log pi - score].

    For the NCE family ``score`` is log Q. The paper's Alg. 1 maximises Q (Eq. 12) itself; we
    maximise log Q, which has the same maximiser for every (s, g), does not let easy goals
    with huge Q dominate the batch, and for h = 1 is exactly the contrastive NCE actor loss
    (alpha log pi - logit). Distance methods pass minus their distance. Leading dimensions
    (seeds side by side) give one loss each.
    """
    return (alpha * log_prob - score).mean(-1)


def alpha_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor,
               target_entropy: float) -> torch.Tensor:
    """
    Learned entropy coefficient, as the official code: alpha * sg(-log pi - target).

    Its gradient raises alpha while the policy's entropy is below ``target_entropy``.
    """
    return (log_alpha.exp() * (-log_prob.detach() - target_entropy)).mean()
