"""
Every algorithm's losses, one function each, written against the paper's equations.

Conventions: ``logits`` are sigmoid (or softmax) logits; a loss is a scalar mean over the
batch; nothing here samples or touches a network, so each loss can be checked by hand. The
two baselines of App. D.1 that are not contrastive: TD3 + HER (``td3_target``,
``td3_her_critic_loss``, ``deterministic_actor_loss``) and GCSL (``gcsl_loss``).
"""
from __future__ import annotations

import math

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

    Leading dimensions (seeds trained side by side, ``training.engine``) give one loss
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
    Leading dimensions (seeds trained side by side) give one loss each.
    """
    label = torch.sigmoid(target_log_ratio.detach())
    # -[C' log C + (1 - C') log(1 - C)], written with softplus for large |logit|.
    bce = label * F.softplus(-logits) + (1 - label) * F.softplus(logits)
    valid = valid.to(logits.dtype)
    return (bce * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)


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


def td3_target(reward: torch.Tensor, next_q: torch.Tensor, gamma: float) -> torch.Tensor:
    """
    TD3's clipped double-Q target (Fujimoto et al. 2018) for the sparse HER reward.

    ``reward`` (B,) is r = 1[s_{t+1} reaches g] (the task's success rule); ``next_q`` (B, 2)
    the two target critics at (s_{t+1}, a~', g), a~' the smoothed target action (the caller
    draws it). y = r + gamma * min(Q1', Q2'), clipped to [0, 1 / (1 - gamma)], the range of
    the true values (HER's clip_return, Andrychowicz et al. 2017, for rewards in {0, 1}).

    No terminal mask (1 - done): as in C-learning, whose target bootstraps from every
    s_{t+1}, reaching the goal does not end an episode (``GoalTask.step`` never terminates)
    and the time limit is a truncation, not a terminal state. So
    Q(s, a, g) = sum_{k>=1} gamma^(k-1) P(s_{t+k} reaches g): the discounted time spent at
    the goal, 1 / (1 - gamma) times C-learning's occupancy of the goal's success region.
    """
    target = reward + gamma * next_q.min(-1).values
    return target.clamp(0.0, 1.0 / (1.0 - gamma)).detach()


def td3_her_critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """
    TD3's critic loss: the squared TD errors of both twins, each averaged over the batch.

    ``q`` (B, 2) are Q1, Q2(s_t, a_t, g), ``target`` (B,) is ``td3_target`` (no gradient):
    mean (Q1 - y)^2 + mean (Q2 - y)^2, as the reference TD3 code sums the two MSEs.
    """
    return ((q - target.detach()[:, None]) ** 2).mean(0).sum()


def deterministic_actor_loss(q1: torch.Tensor, action: torch.Tensor | None = None,
                             action_l2: float = 0.0) -> torch.Tensor:
    """
    TD3's actor loss -mean Q1(s, mu(s, g), g), plus HER's action penalty.

    ``q1`` (B,) is Q1 at the policy's own action ``action`` (B, A), in units of the [-1, 1]
    box. HER (Andrychowicz et al. 2017, ``action_l2 = 1``) adds action_l2 * mean(mu^2) over
    every row and coordinate: without it the deterministic actor drifts to the box's corners,
    where tanh saturates and its gradient vanishes.
    """
    loss = -q1.mean()
    if action is not None and action_l2:
        loss = loss + action_l2 * action.pow(2).mean()
    return loss


GCSL_ACTION_EPS = 1e-6


def gcsl_loss(mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor,
              eps: float = GCSL_ACTION_EPS) -> torch.Tensor:
    """
    Return the loss of GCSL (Ghosh et al. 2019): -mean log pi(a_t | s_t, g) of the replay.

    pi is the tanh-squashed Gaussian of ``TanhGaussianActor`` (``mean``, ``log_std`` (B, A)
    before the tanh), so with u = atanh(a):

        log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - a_i^2)]

    (change of variables a = tanh(u), da/du = 1 - tanh(u)^2). Stored actions can be exactly
    +-1 (a float32 tanh saturates for |u| > ~9; exploration noise is clipped to the box), where
    atanh is infinite, so ``action`` is first clipped to [-1 + eps, 1 - eps]: |u| <= 7.25 for
    eps = 1e-6. The Jacobian term has no parameter in it (it leaves the gradient alone) but is
    kept so that the value is the exact negative log-likelihood of the clipped action.
    """
    a = action.clamp(-1.0 + eps, 1.0 - eps)
    u = torch.atanh(a)
    gauss = (-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std
             - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_det = torch.log1p(-a * a).sum(-1)
    return -(gauss - log_det).mean()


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
