"""
Goal-conditioned actor-critic agents: Distributional NCE and the paper's baselines.

Read top to bottom: ``update`` relabels a batch, takes one gradient step on the critic with
the loss of ``config.algo`` (its row's ``critic_step`` in ``training.steps``), then one SAC
step on the actor, which maximises that critic's score of its own action with half of its
goals swapped for goals of other rows ("random goals", Table 1). The NCE family (DNCE, its
consistency variants and contrastive NCE) is the exception: its update is
``training.engine``'s, of which this agent is the one-seed case. The algorithm names and
what each needs live in ``training.algorithms``; the losses in ``training.losses``.

The two non-contrastive baselines of App. D.1 differ in the actor step (``_actor_steps`` per
``Algorithm.actor``): TD3 + HER trains a deterministic actor (the mode tanh(mean) of the
same Gaussian actor network) on Q1 every ``policy_delay`` updates, and GCSL has no critic
and fits the actor to the replay's actions by maximum likelihood.

Image tasks (a spec with ``image_shape``) get Atari-CNN networks and a learned entropy
coefficient (target entropy 0, as the official code); state tasks use ``config.alpha``.
"""
from __future__ import annotations

import contextlib
import copy

import numpy as np
import torch

from sim_bridge.tasks import TaskSpec
from training import algorithms, losses, steps
from training.config import TrainConfig
from training.engine import Engine
from training.engine_checks import ENGINE_FAMILIES, resolve_precision
from training.networks import (AtariTorso, DistributionalCritic, LogAlpha, TanhGaussianActor,
                               TwinCritic, TwinQ, squashed_gaussian)
from training.replay import EpisodeReplay
from training.transitions import sample_with_steps

# TD3 (Fujimoto et al. 2018): exploration noise N(0, 0.1^2), in units of the [-1, 1] action
# box (its target smoothing noise is ``steps.td3_target``'s).
TD3_EXPLORATION_NOISE = 0.1
# HER (Andrychowicz et al. 2017; the baselines' her defaults): a uniform random action with
# probability 0.3 while exploring (random_eps), and the actor's L2 action penalty (action_l2).
HER_RANDOM_ACTION_RATIO, HER_ACTION_L2 = 0.3, 1.0
# HER 'future' with k = 4 relabelled goals per original one: 1 - 1/(1 + k) = 0.8 of the goals.
HER_FUTURE_RATIO = 0.8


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


def descend(optimizer: torch.optim.Optimizer, loss: torch.Tensor, module) -> float:
    """One gradient step of ``optimizer`` on ``loss``; return ``module``'s gradient norm."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    norm = grad_norm(module.parameters())
    optimizer.step()
    return norm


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
        if self.algo.success_reward and self.image_shape is not None:
            raise ValueError(f'algo {self.algo.name!r} needs goal positions for its reward: '
                             f'state tasks only')
        # HER's normaliser (td3_her, mc_regression_norm): of state vectors only.
        self.normalizes = self.algo.input_normalizer
        if self.normalizes and self.image_shape is not None:
            raise ValueError(f'algo {self.algo.name!r} normalises state vectors; task '
                             f'{spec.name!r} has images')
        self.actor = TanhGaussianActor(spec.obs_dim, spec.action_dim, config.hidden,
                                       self.image_shape,
                                       normalize_input=self.normalizes).to(device)
        bins = config.bins if self.algo.distributional else 1

        def make_critic():
            return DistributionalCritic(spec.state_dim, spec.action_dim, spec.state_dim, bins,
                                        config.repr_dim, config.hidden, self.image_shape,
                                        normalize_input=self.normalizes)

        self.critic = self.critic_optimizer = None
        if self.algo.critic == 'mlp':
            self.critic = TwinQ(spec.state_dim, spec.action_dim, spec.state_dim,
                                config.hidden, normalize_input=self.normalizes).to(device)
        elif self.algo.critic:
            self.critic = (TwinCritic(make_critic) if self.algo.temporal_difference
                           else make_critic()).to(device)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(),
                                                lr=config.learning_rate, fused=True)
        if self.critic is not None:
            self.critic_optimizer = torch.optim.Adam(self.critic.parameters(),
                                                     lr=config.learning_rate, fused=True)
        self.target_critic = self.target_actor = None
        if self.algo.temporal_difference:
            self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        if self.algo.actor == 'deterministic':  # TD3's target policy, EMA of the actor
            self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.log_alpha = self.alpha_optimizer = None
        if self.image_shape is not None and self.algo.actor == 'sac':
            self.log_alpha = LogAlpha().to(device)
            self.alpha_optimizer = torch.optim.Adam(self.log_alpha.parameters(),
                                                    lr=config.learning_rate, fused=True)
        # bf16 (config.precision): the engine's GEMMs (NCE family) and the Atari CNNs.
        self.precision = 'fp32'
        if self.image_shape is not None or self.algo.family in ENGINE_FAMILIES:
            self.precision = resolve_precision(config.precision, device)
        if self.image_shape is not None:
            for module in self.modules_to_save().values():
                for torso in module.modules():
                    if isinstance(torso, AtariTorso):
                        torso.bf16 = self.precision == 'bf16'
        # The training.engine that updates this agent (NCE family): its own, made at the first
        # update (after a checkpoint has loaded), or the K-seed engine it was put in.
        self.engine = None
        self.updates = 0
        # Metrics of the last actor step, reported by the updates between (policy_delay > 1).
        self._actor_metrics: dict[str, float] = {}
        # How the actor learns, by ``Algorithm.actor``.
        self._actor_steps = {'sac': self._actor_sac, 'deterministic': self._actor_deterministic,
                             'supervised': self._actor_supervised}

    def modules_to_save(self) -> dict[str, torch.nn.Module]:
        """Every module a checkpoint holds: 'actor', 'critic' (if any) and ``extra_modules``."""
        critic = {} if self.critic is None else {'critic': self.critic}
        return {'actor': self.actor, **critic, **self.extra_modules()}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Every optimizer a checkpoint holds: 'actor', 'critic' (if any) and the extra ones."""
        if self.engine is not None:
            self.engine.export_optimizer_state()
        critic = {} if self.critic_optimizer is None else {'critic': self.critic_optimizer}
        return {'actor': self.actor_optimizer, **critic, **self.extra_optimizers()}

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
        if self.target_actor is not None:
            extra['target_actor'] = self.target_actor
        if self.log_alpha is not None:
            extra['log_alpha'] = self.log_alpha
        return extra

    def extra_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {} if self.alpha_optimizer is None else {'log_alpha': self.alpha_optimizer}

    def sample_batch(self, replay: EpisodeReplay, rng: np.random.Generator) -> dict:
        """Sample a training batch with whatever later steps this algorithm needs."""
        cfg = self.config
        if not self.algo.batch_keys:
            return replay.sample(cfg.batch_size, cfg.gamma, rng, hindsight=self.algo.hindsight)
        max_step = cfg.bins - 1 if self.algo.consistency == 'multi_step' else 1
        return sample_with_steps(replay, cfg.batch_size, cfg.gamma, rng, max_step,
                                 self.algo.hindsight)

    def act(self, obs: np.ndarray, deterministic: bool, actor=None,
            generator: torch.Generator | None = None) -> np.ndarray:
        """
        Actions for a batch of observations: the policy mode, or the exploring policy.

        ``actor`` and ``generator`` replace the agent's own (a collector thread acts with a
        copy of the actor and random numbers of its own while the learner updates).

        Exploring is sampling the Gaussian, except for TD3's deterministic actor: uniform
        random actions before its first update (TD3's start steps; ``min_replay`` is
        collected "with random actions"), then the mode plus N(0, 0.1^2) noise, clipped to
        the action box, replaced by a uniform random action with probability 0.3 (HER's
        random_eps: the sparse reward needs states the near-deterministic policy never
        visits).
        """
        actor = self.actor if actor is None else actor
        generator = self.generator if generator is None else generator
        with torch.no_grad():
            obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
            if deterministic:
                action = actor.mode(obs_t)
            elif self.algo.actor != 'deterministic':
                action = actor.sample(obs_t, generator)[0]
            else:
                mode = actor.mode(obs_t)
                if self.updates == 0:
                    action = torch.rand(mode.shape, generator=generator) * 2 - 1
                else:
                    noise = torch.randn(mode.shape, generator=generator)
                    action = (mode.cpu() + TD3_EXPLORATION_NOISE * noise).clamp(-1.0, 1.0)
                    uniform = torch.rand(mode.shape, generator=generator) * 2 - 1
                    random_row = torch.rand(mode.shape[:-1] + (1,), generator=generator)
                    action = torch.where(random_row < HER_RANDOM_ACTION_RATIO, uniform, action)
        return action.cpu().numpy()

    def to_tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for key, value in batch.items():
            dtype = torch.float32 if value.dtype.kind in 'fu' else None
            out[key] = torch.as_tensor(value, dtype=dtype, device=self.device)
        return out

    def relabel(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """
        Goals from the batch's future states (and, for TD, the achieved goal of s_{t+1}).

        TD3 + HER (``success_reward``): HER's 'future' strategy keeps the future-state goal
        of a row with probability 0.8 (k = 4); the replay stores no commanded goals (it is
        reward-free, as the official contrastive RL code), so the other rows take the goal of
        the previous row, another episode's future state: a draw from the goal marginal, as
        the actor's and C-learning's random goals. The reward is the task's success rule,
        r = 1[goal_reached(goal_from_state(s_{t+1}), g)].
        """
        batch = dict(batch)
        batch['goal'] = self.spec.goal_from_state(batch['future_state'])
        if self.algo.temporal_difference:
            batch['next_goal'] = self.spec.goal_from_state(batch['next_state'])
        if self.algo.success_reward:
            goal = batch['goal']
            # Drawn from the CPU generator, as the actor's random goals.
            keep = (torch.rand(len(goal), generator=self.generator) < HER_FUTURE_RATIO).numpy()
            batch['goal'] = np.where(keep[:, None], goal, np.roll(goal, 1, axis=0))
            batch['reward'] = self.spec.goal_reached(batch['next_goal'], batch['goal']).astype(
                np.float32)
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
    def update(self, batch: dict[str, np.ndarray], metrics: bool = True
               ) -> dict[str, float] | None:
        """
        One critic step then one actor step; returns the metrics as floats.

        A non-finite loss gives non-finite metrics, not an exception (the trainer decides).
        ``metrics=False`` lets the NCE family's engine skip reducing and copying them (it
        returns None then); the other algorithms always report them.

        ``critic_accuracy`` is the critic's accuracy at its own training task: the positive
        ranked first among the batch's goals (NCE family, C-learning), the true bin
        (distance classifier) or the rounded distance (MC regression).
        """
        missing = self.algo.batch_keys - set(batch)
        if missing:
            raise KeyError(f'algo {self.algo.name!r} needs batches from Agent.sample_batch '
                           f'(missing {sorted(missing)})')
        if self.algo.family in ENGINE_FAMILIES:
            if self.engine is None:
                Engine([self], self.precision)
            if self.engine.k > 1:
                raise RuntimeError("this agent is one seed of a batched engine: update the "
                                   "engine with every seed's batch")
            out = self.engine.update([batch], metrics)
            return None if out is None else out[0]
        b = self.to_tensors(self.relabel(batch))
        if self.normalizes:
            self._update_normalizers(b)
        metrics: dict[str, float] = {}
        if self.critic is not None:
            critic_loss, metrics = steps.CRITIC_STEPS[self.algo.critic_step](self, b)
            metrics['critic_grad_norm'] = descend(self.critic_optimizer, critic_loss,
                                                  self.critic)
            metrics['critic_loss'] = critic_loss.item()
        # TD3's delayed policy updates: the actor and the targets move on every
        # policy_delay-th update (the 2nd, 4th, ... for 2, as the reference code).
        delay = self.algo.policy_delay
        if self.updates % delay == delay - 1:
            self._actor_metrics = self._actor_steps[self.algo.actor](b)
            for target, online in ((self.target_critic, self.critic),
                                   (self.target_actor, self.actor)):
                if target is not None:
                    # EMA target (rate tau), as optax.incremental_update in the official code.
                    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()),
                                         self.config.tau)
        metrics.update(self._actor_metrics)
        self.updates += 1
        return metrics

    def _update_normalizers(self, b) -> None:
        """
        Fit HER's normaliser to this batch's (state, goal) rows, before either step.

        HER fits it to each new episode's relabelled transitions; the relabelled batches are
        draws from the same law. One set of statistics, copied into every network that reads
        [state, goal], so actor, critic and their targets see the same inputs (copied, not
        one shared module: safetensors refuses to save tensors that share memory).
        """
        master = self.actor.input_norm
        master.update(torch.cat([b['state'], b['goal']], dim=-1))
        for module in (self.critic, self.target_critic, self.target_actor):
            if module is not None:   # mc_regression_norm has no target networks
                module.input_norm.load_state_dict(master.state_dict())

    def _actor_sac(self, b) -> dict[str, float]:
        cfg = self.config
        goal = b['goal']
        # Random numbers from the CPU generator: CUDA and CPU runs draw the same ones.
        swap = torch.rand(goal.shape[0], generator=self.generator) < cfg.actor_random_goal_ratio
        goal = torch.where(swap.to(self.device)[:, None], goal.roll(1, dims=0), goal)
        action, log_prob = self.actor.sample(self.policy_obs(b['state'], goal), self.generator)
        with frozen(self.critic):
            score = steps.ACTOR_SCORES[self.algo.actor_score](self, b['state'], action, goal)
        alpha = self.alpha
        actor_loss = losses.goal_conditioned_actor_loss(score, log_prob, alpha)
        norm = descend(self.actor_optimizer, actor_loss, self.actor)
        metrics = {'actor_loss': actor_loss.item(), 'entropy': -log_prob.mean().item(),
                   'actor_grad_norm': norm}
        if self.log_alpha is not None:
            loss = losses.alpha_loss(self.log_alpha.value, log_prob, algorithms.TARGET_ENTROPY)
            self.alpha_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.alpha_optimizer.step()
            metrics['alpha'] = float(alpha)
        return metrics

    def _actor_deterministic(self, b) -> dict[str, float]:
        """
        TD3's actor step: maximise Q1(s, mu(s, g), g) - mean(mu^2) with mu = tanh(mean).

        The actor network is the Gaussian one of the other algorithms, so checkpoints,
        evaluation and the policy node's numpy actor (which acts with the mode) read it
        unchanged; its log_std head is not trained. The goals are the critic's (HER-mixed)
        goals: the random goals of the SAC step are already HER's non-relabelled 20 %.
        """
        action = self.actor.mode(self.policy_obs(b['state'], b['goal']))
        with frozen(self.critic):
            q1 = steps.ACTOR_SCORES[self.algo.actor_score](self, b['state'], action, b['goal'])
        actor_loss = losses.deterministic_actor_loss(q1, action, HER_ACTION_L2)
        norm = descend(self.actor_optimizer, actor_loss, self.actor)
        return {'actor_loss': actor_loss.item(), 'actor_grad_norm': norm}

    def _actor_supervised(self, b) -> dict[str, float]:
        """
        Fit the actor (GCSL): maximum likelihood of a_t given (s_t, g = a later state).

        No goal swapping: a goal of another row would make a_t a wrong label. ``entropy`` is
        a one-sample estimate of the policy's entropy (no gradient), for the logs.
        """
        mean, log_std = self.actor.distribution(self.policy_obs(b['state'], b['goal']))
        actor_loss = losses.gcsl_loss(mean, log_std, b['action'])
        norm = descend(self.actor_optimizer, actor_loss, self.actor)
        with torch.no_grad():
            noise = torch.randn(mean.shape, dtype=mean.dtype, generator=self.generator)
            log_prob = squashed_gaussian(mean, log_std, noise.to(mean.device))[1]
        return {'actor_loss': actor_loss.item(), 'actor_grad_norm': norm,
                'entropy': -log_prob.mean().item()}
