"""
Goal-conditioned actor-critic agents: Distributional NCE and the paper's baselines.

Read top to bottom: ``update`` relabels a batch, takes one gradient step on the critic with
the loss of ``config.algo`` (one ``_critic_*`` method per algorithm family), then one SAC
step on the actor, which maximises that critic's score of its own action with half of its
goals swapped for goals of other rows ("random goals", Table 1). The algorithm names and
what each needs live in ``training.algorithms``; the losses in ``training.losses``.

Image tasks (a spec with ``image_shape``) get Atari-CNN networks and a learned entropy
coefficient (target entropy 0, as the official code); state tasks use ``config.alpha``.
"""
from __future__ import annotations

import contextlib
import copy

import numpy as np
import torch

from sim_bridge.tasks import TaskSpec
from training import algorithms, losses, quantities
from training.config import TrainConfig
from training.networks import (AtariTorso, DistributionalCritic, LogAlpha, TanhGaussianActor,
                               TwinCritic)
from training.replay import EpisodeReplay
from training.transitions import sample_with_steps

TARGET_ENTROPY = 0.0   # for the learned alpha of image tasks (official contrastive RL code)
C_LEARNING_MAX_WEIGHT = 20.0


def pick_device(name: str | None = None) -> torch.device:
    if name in (None, '', 'auto'):
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    device = torch.device(name)
    if device.type == 'cuda' and not torch.cuda.is_available():
        raise ValueError(f'device {name!r} requested but CUDA is not available')
    return device


@contextlib.contextmanager
def frozen(module: torch.nn.Module):
    """No parameter gradients for ``module`` (gradients still flow through it to inputs)."""
    module.requires_grad_(False)
    try:
        yield
    finally:
        module.requires_grad_(True)


def grad_norm(parameters) -> float:
    """L2 norm of all gradients of ``parameters`` together (what progress.csv logs)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return 0.0
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads))).item()


class Agent:
    def __init__(self, spec: TaskSpec, config: TrainConfig, device: torch.device,
                 generator: torch.Generator | None = None):
        self.spec, self.config, self.device = spec, config, device
        # The CPU generator of this agent's sampling noise; None is torch's global one. A run
        # gives each seed its own, so seeds trained side by side draw what they would alone.
        self.generator = generator
        self.algo = algorithms.get(config.algo)
        image_shape = getattr(spec, 'image_shape', None)
        self.image_shape = tuple(image_shape) if image_shape else None
        self.actor = TanhGaussianActor(spec.obs_dim, spec.action_dim, config.hidden,
                                       self.image_shape).to(device)
        bins = config.bins if self.algo.distributional else 1

        def make_critic():
            return DistributionalCritic(spec.state_dim, spec.action_dim, spec.state_dim, bins,
                                        config.repr_dim, config.hidden, self.image_shape)

        self.critic = (TwinCritic(make_critic) if self.algo.temporal_difference
                       else make_critic()).to(device)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(),
                                                lr=config.learning_rate, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(),
                                                 lr=config.learning_rate, fused=True)
        self.target_critic = None
        if self.algo.temporal_difference:
            self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = self.alpha_optimizer = None
        if self.image_shape is not None:
            self.log_alpha = LogAlpha().to(device)
            self.alpha_optimizer = torch.optim.Adam(self.log_alpha.parameters(),
                                                    lr=config.learning_rate)
        # bf16 (config.precision) applies to the Atari CNNs here; batched state-task updates
        # take it in training.seed_batch.
        self.precision = 'fp32'
        if self.image_shape is not None:
            from training.seed_batch import resolve_precision
            self.precision = resolve_precision(config.precision, device)
            for module in self.modules_to_save().values():
                for torso in module.modules():
                    if isinstance(torso, AtariTorso):
                        torso.bf16 = self.precision == 'bf16'
        self.updates = 0

    def modules_to_save(self) -> dict[str, torch.nn.Module]:
        """Every module a checkpoint holds: 'actor', 'critic' and ``extra_modules``."""
        return {'actor': self.actor, 'critic': self.critic, **self.extra_modules()}

    def rng_state(self) -> torch.Tensor:
        """State of the generator this agent samples from (saved for resume)."""
        return (self.generator or torch.default_generator).get_state()

    def set_rng_state(self, state: torch.Tensor) -> None:
        (self.generator or torch.default_generator).set_state(state)

    # -- what the trainer and checkpoints need besides actor and critic --------------------
    def extra_modules(self) -> dict[str, torch.nn.Module]:
        """Modules to checkpoint besides 'actor' and 'critic' (empty for DNCE)."""
        extra = {}
        if self.target_critic is not None:
            extra['target_critic'] = self.target_critic
        if self.log_alpha is not None:
            extra['log_alpha'] = self.log_alpha
        return extra

    def extra_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {} if self.alpha_optimizer is None else {'log_alpha': self.alpha_optimizer}

    def sample_batch(self, replay: EpisodeReplay, rng: np.random.Generator) -> dict:
        """Sample a training batch with whatever later steps this algorithm needs."""
        cfg = self.config
        if not self.algo.batch_keys:
            return replay.sample(cfg.batch_size, cfg.gamma, rng)
        max_step = cfg.bins - 1 if self.algo.consistency == 'multi_step' else 1
        return sample_with_steps(replay, cfg.batch_size, cfg.gamma, rng, max_step)

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        with torch.no_grad():
            obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
            action = (self.actor.mode(obs_t) if deterministic
                      else self.actor.sample(obs_t, self.generator)[0])
        return action.cpu().numpy()

    def to_tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for key, value in batch.items():
            dtype = torch.float32 if value.dtype.kind in 'fu' else None
            out[key] = torch.as_tensor(value, dtype=dtype, device=self.device)
        return out

    def relabel(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        batch = dict(batch)
        batch['goal'] = self.spec.goal_from_state(batch['future_state'])
        if self.algo.temporal_difference:
            batch['next_goal'] = self.spec.goal_from_state(batch['next_state'])
        return batch

    def policy_obs(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """
        Build the actor's input for (state, goal).

        [state, goal] for vector tasks; for images the two images stacked along channels,
        (B, H, W, 2C): exactly the observation layout the image tasks emit.
        """
        if self.image_shape is not None:
            state = state.reshape(-1, *self.image_shape)
            goal = goal.reshape(-1, *self.image_shape)
        return torch.cat([state, goal], dim=-1)

    @property
    def alpha(self) -> float | torch.Tensor:
        if self.log_alpha is None:
            return self.config.alpha
        return self.log_alpha.value.exp().detach()

    # -- one update ------------------------------------------------------------------------
    def update(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        """
        One critic step then one actor step; returns the metrics as floats.

        A non-finite loss gives non-finite metrics, not an exception (the trainer decides).

        ``critic_accuracy`` is the critic's accuracy at its own training task: the positive
        ranked first among the batch's goals (NCE family, C-learning), the true bin
        (distance classifier) or the rounded distance (MC regression).
        """
        missing = self.algo.batch_keys - set(batch)
        if missing:
            raise KeyError(f'algo {self.algo.name!r} needs batches from Agent.sample_batch '
                           f'(missing {sorted(missing)})')
        b = self.to_tensors(self.relabel(batch))
        critic_loss, metrics = getattr(self, '_critic_' + self.algo.family)(b)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        metrics['critic_grad_norm'] = grad_norm(self.critic.parameters())
        self.critic_optimizer.step()
        if self.target_critic is not None:
            # EMA target (rate tau), as optax.incremental_update in the official code.
            torch._foreach_lerp_(list(self.target_critic.parameters()),
                                 list(self.critic.parameters()), self.config.tau)
        metrics['critic_loss'] = critic_loss.item()
        metrics.update(self._actor_step(b))
        self.updates += 1
        return metrics

    def _critic_dnce(self, b):
        """Binary NCE per bin (Alg. 1, Eq. 3) [+ temporal consistency, Eq. 14 / 18]."""
        cfg = self.config
        bins = quantities.bin_of_offset(b['offset'], cfg.bins)
        own_bin, g_repr = self.critic.own_bin_forward(b['state'], b['action'], b['goal'], bins)
        loss = losses.dnce_critic_loss(own_bin)
        metrics = {'critic_accuracy': self._top1(own_bin)}
        if self.algo.consistency:
            # Target from the same goal k steps later, with the replay's recorded a_{t+k}
            # (the critic models the average hindsight-relabelled policy of the replay).
            steps = b['mid_offset']
            valid = b['mid_valid'] & quantities.consistency_valid(b['offset'], steps, cfg.bins)
            with torch.no_grad():
                future = self.critic.diagonal_logits(
                    self.critic.encode_sa(b['mid_state'], b['mid_action']), g_repr)
                target = quantities.consistency_target(future, bins, steps, cfg.gamma)
            consistency = losses.temporal_consistency_loss(own_bin.diagonal(), target, valid)
            loss = loss + cfg.consistency_weight * consistency
            metrics['consistency_loss'] = consistency.item()
        return loss, metrics

    def _critic_cnce(self, b):
        logits = self.critic(b['state'], b['action'], b['goal'])[..., 0]
        return losses.cnce_critic_loss(logits), {'critic_accuracy': self._top1(logits)}

    def _critic_ensemble(self, b):
        logits = self.critic(b['state'], b['action'], b['goal'])
        return (losses.ensemble_critic_loss(logits),
                {'critic_accuracy': self._top1(logits.mean(-1))})

    def _critic_c_learning(self, b):
        """C-learning as the official code: positives s_{t+1}, random goals = other rows'."""
        logits = self.critic.pairwise(b['state'], b['action'], b['next_goal'])
        rows = torch.arange(logits.shape[0], device=self.device)
        other = rows.roll(-1)  # row i's random goal is row i+1's next state
        random_goal = b['next_goal'][other]
        with torch.no_grad():
            next_action = self.actor.sample(self.policy_obs(b['next_state'], random_goal),
                                            self.generator)[0]
            next_logits = self.target_critic.diagonal(b['next_state'], next_action, random_goal)
            # w = C'/(1-C') of the smaller twin, = exp(min logit); clipped to [0, 20].
            weight = next_logits.min(-1).values.exp().clamp(max=C_LEARNING_MAX_WEIGHT)
        loss = losses.c_learning_critic_loss(logits[rows, rows], logits[rows, other], weight,
                                             self.config.gamma)
        return loss, {'critic_accuracy': self._top1(logits.mean(-1)),
                      'td_weight': weight.mean().item()}

    def _critic_mc_regression(self, b):
        critic = self.critic
        predicted = critic.diagonal_logits(*critic.encode(b['state'], b['action'], b['goal']))
        predicted = predicted[..., 0]
        hit = (predicted.detach().round() == b['offset']).float().mean().item()
        return losses.mc_regression_loss(predicted, b['offset']), {'critic_accuracy': hit}

    def _critic_distance_classifier(self, b):
        bins = quantities.bin_of_offset(b['offset'], self.config.bins)
        critic = self.critic
        logits = critic.diagonal_logits(*critic.encode(b['state'], b['action'], b['goal']))
        hit = (logits.detach().argmax(-1) == bins).float().mean().item()
        return losses.distance_classifier_loss(logits, bins), {'critic_accuracy': hit}

    def _top1(self, logits: torch.Tensor) -> float:
        rows = torch.arange(logits.shape[0], device=logits.device)
        return (logits.detach().argmax(1) == rows).float().mean().item()

    def _actor_score(self, state, action, goal) -> torch.Tensor:
        """Score that the actor maximises, per row: log Q, or minus a distance."""
        name, critic = self.algo.family, self.critic
        if name == 'c_learning':
            return critic.diagonal(state, action, goal).min(-1).values  # twin-Q min
        diagonal = critic.diagonal_logits(*critic.encode(state, action, goal))
        if name in ('dnce', 'cnce'):
            return quantities.log_q(diagonal, self.config.gamma)  # Eq. 12 (h = 1: the logit)
        if name == 'ensemble':
            return diagonal.mean(-1)  # every head estimates the same log Q (+ a constant)
        if name == 'mc_regression':
            return -diagonal[..., 0]
        if name == 'distance_classifier':
            return -quantities.expected_bin_distance(torch.softmax(diagonal, -1))
        raise AssertionError(name)

    def _actor_step(self, b) -> dict[str, float]:
        cfg = self.config
        goal = b['goal']
        # Random numbers from the CPU generator: CUDA and CPU runs draw the same ones.
        swap = torch.rand(goal.shape[0], generator=self.generator) < cfg.actor_random_goal_ratio
        goal = torch.where(swap.to(self.device)[:, None], goal.roll(1, dims=0), goal)
        action, log_prob = self.actor.sample(self.policy_obs(b['state'], goal), self.generator)
        with frozen(self.critic):
            score = self._actor_score(b['state'], action, goal)
        alpha = self.alpha
        actor_loss = losses.goal_conditioned_actor_loss(score, log_prob, alpha)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        norm = grad_norm(self.actor.parameters())
        self.actor_optimizer.step()
        metrics = {'actor_loss': actor_loss.item(), 'entropy': -log_prob.mean().item(),
                   'actor_grad_norm': norm}
        if self.log_alpha is not None:
            loss = losses.alpha_loss(self.log_alpha.value, log_prob, TARGET_ENTROPY)
            self.alpha_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.alpha_optimizer.step()
            metrics['alpha'] = float(alpha)
        return metrics
