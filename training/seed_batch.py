"""
Seed batching: K agents of one configuration updated together, in bmm-shaped kernels.

Every seed keeps its own networks, optimizer state, replay, envs and random streams; only
the arithmetic is shared. The parameters of the K agents live in stacked tensors (the fp32
master weights) of which each agent's own module parameters are views, so an agent acts,
evaluates and checkpoints exactly as a single-seed agent does, and its checkpoint has the
single-seed layout. One stacked Adam is K independent Adams, since Adam is elementwise and the
seeds update in lockstep (the same step count).

Kernels: the sa- and g-encoders of all K critics are one stacked MLP over 2K members (the
g-encoder's input zero-padded to the sa-encoder's width), so each critic layer is a single
batched GEMM except the sa-encoders' last layer under the DNCE loss: on a CPU, as the single
agent, each seed's rows are grouped by bin and only their own bin's outputs and products with
the goals are computed (K * h small GEMMs, ~1/h of the dense work there); on a GPU the dense
own-bin product (one (B, h*d) x (h*d, B) GEMM per seed). The actor's mean and log-std heads
are one GEMM. Whether K seeds should batch at all is ``batching_pays``. ``precision='bf16'``
runs those GEMMs in bfloat16 (AMX on CPUs that have it, tensor cores on CUDA) from the fp32
master weights, and keeps the losses, softplus and log-sum-exp terms, gradients and Adam in
fp32.

Supported: the DNCE family (with or without temporal consistency) and contrastive NCE on state
tasks (``unsupported_reason``); other algorithms train their seeds one after another.
"""
from __future__ import annotations

import os
import warnings

import torch
from torch.nn import functional as F

from sim_bridge import tasks
from training import losses, quantities
from training.networks import LOG_STD_MAX, LOG_STD_MIN, own_bin_grouped, squashed_gaussian

PRECISIONS = ('fp32', 'bf16', 'auto')
_DTYPES = {'fp32': torch.float32, 'bf16': torch.bfloat16}
_warned_bf16 = False


# -- bad input ----------------------------------------------------------------------------
def check_seeds(seeds) -> list[int]:
    """Return the seeds as a list, or raise ValueError naming the duplicates."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError('--seeds needs at least one seed')
    duplicates = sorted({s for s in seeds if seeds.count(s) > 1})
    if duplicates:
        raise ValueError(f'--seeds lists {", ".join(map(str, duplicates))} more than once; '
                         f'every seed trains its own agent and writes its own run directory, '
                         f'so give each seed once')
    negative = [s for s in seeds if s < 0]
    if negative:
        raise ValueError(f'seeds must be >= 0, got {negative}')
    return seeds


def check_tasks(names) -> list[str]:
    """
    Return the task names as a list, or raise ValueError naming what keeps them apart.

    Agents of different tasks share one batched update when their networks have the same
    shapes (observation and action sizes) and their episodes the same length: the seeds of a
    batch collect in lockstep. sawyer_push and sawyer_bin are such a pair.
    """
    names = [str(n) for n in names]
    if not names:
        raise ValueError('--tasks needs at least one task')
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f'--tasks lists {", ".join(duplicates)} more than once')
    specs = [tasks.get_spec(n) for n in names]
    first = specs[0]
    for spec in specs[1:]:
        for what in ('obs_dim', 'action_dim', 'episode_steps', 'is_image'):
            if getattr(spec, what) != getattr(first, what):
                raise ValueError(
                    f'tasks {first.name} and {spec.name} cannot train in one batch: {what} '
                    f'{getattr(first, what)} vs {getattr(spec, what)} (batched tasks need '
                    f'the same observation and action sizes and episode length)')
    return names


def bf16_supported(device: torch.device) -> bool:
    """Whether bfloat16 GEMMs are native here (CUDA with bf16, or a CPU with AVX512-BF16/AMX)."""
    if device.type == 'cuda':
        return torch.cuda.is_bf16_supported()
    return bool(torch.backends.mkldnn.is_available()
                and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def bf16_native(device: torch.device) -> bool:
    """
    Whether bfloat16 GEMMs are faster than fp32 here.

    That is CUDA with bf16, or a CPU that multiplies bf16 natively (AVX512-BF16 or AMX).
    oneDNN also computes bf16 on plain AVX-512 by converting to fp32, which is ~3x slower than
    fp32 itself (seen on an AVX-512 Xeon without AVX512-BF16): there bf16 is supported but
    not native.
    """
    if device.type == 'cuda':
        return torch.cuda.is_bf16_supported()
    native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    return bool(native and bf16_supported(device))


def resolve_precision(precision: str, device: torch.device, supported=bf16_supported,
                      native=bf16_native) -> str:
    """
    Return the precision to train in.

    'auto' is bf16 where it is native (faster), else fp32; bf16 falls back to fp32 (one
    warning) where it cannot be computed at all.
    """
    global _warned_bf16
    if precision not in PRECISIONS:
        raise ValueError(f'precision must be one of {", ".join(PRECISIONS)}, got {precision!r}')
    if precision == 'auto':
        return 'bf16' if native(device) else 'fp32'
    if precision == 'bf16' and not supported(device):
        if not _warned_bf16:
            warnings.warn(f'precision bf16 is not supported on this {device.type} (no native '
                          f'bfloat16 matmul); training in fp32 instead', RuntimeWarning,
                          stacklevel=2)
            _warned_bf16 = True
        return 'fp32'
    return precision


def available_memory(device: torch.device) -> int:
    """Bytes this process may still allocate: MemAvailable (CPU) or free GPU memory."""
    if device.type == 'cuda':
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open('/proc/meminfo') as f:
            for line in f:
                if line.startswith('MemAvailable:'):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE')


def seed_memory(config, spec) -> dict[str, int]:
    """
    Bytes one seed needs at its largest: replay filled to capacity, networks, training state.

    Networks count four times (weights, gradients and Adam's two moments) and the activations
    of one update are bounded generously by the batch times every layer's width.
    """
    state_bytes = spec.state_dim * (1 if spec.is_image else 4)
    replay = config.replay_capacity * (state_bytes + 4 * spec.action_dim)
    dims = [spec.state_dim + spec.action_dim, *config.hidden, config.bins * config.repr_dim]
    params = 2 * sum((a + 1) * b for a, b in zip(dims, dims[1:]))           # critic
    actor = [spec.obs_dim, *config.hidden, 2 * spec.action_dim]
    params += sum((a + 1) * b for a, b in zip(actor, actor[1:]))
    if spec.is_image:
        params += 3 * 2_000_000  # three Atari CNNs are < 2 M parameters each
    activations = 16 * config.batch_size * (sum(dims) + sum(actor)) * 4
    if spec.is_image:
        activations += 16 * config.batch_size * spec.state_dim * 4
    return {'replay': replay, 'networks': 16 * params, 'activations': activations}


def check_memory(config, spec, seeds: int, device: torch.device,
                 available: int | None = None) -> None:
    """Refuse ``seeds`` agents that would not fit, naming the largest number that does."""
    need = seed_memory(config, spec)
    host = need['replay'] + (need['networks'] + need['activations']
                             if device.type == 'cpu' else 0)
    free = available_memory(torch.device('cpu')) if available is None else available
    fits = free // max(host, 1)
    where = 'memory'
    if device.type == 'cuda':
        gpu = need['networks'] + need['activations']
        gpu_free = available_memory(device) if available is None else available
        if gpu_free // gpu < fits:
            fits, where, host, free = gpu_free // gpu, 'GPU memory', gpu, gpu_free
    if seeds <= fits:
        return
    gib = 2 ** 30
    largest = (f'the largest number of seeds that fits is {fits}' if fits >= 1 else
               'not even one seed fits: lower replay_capacity or batch_size')
    raise MemoryError(f'{seeds} seeds need about {seeds * host / gib:.1f} GiB of {where} '
                      f'({host / gib:.2f} GiB each: a replay of {config.replay_capacity} '
                      f'transitions, networks and optimizer state), but {free / gib:.1f} GiB '
                      f'is available; {largest} (or lower replay_capacity)')


def batching_pays(setting: str, seeds: int, precision: str, device: torch.device,
                  family: str) -> bool:
    """
    Whether ``seeds`` agents of an algorithm ``family`` that batches update through SeedBatch.

    'auto' batches in bf16 (only the engine computes it), on a GPU (one launch for K seeds;
    not measured, no GPU was lent), and for cnce on a CPU in fp32, where five seeds batched
    did 1.33x the seed-updates/s of the same five agents one after another (``dnce bench
    update``, 2-core AVX-512 Xeon, one thread: ``cnce_k5_batched_fp32_vs_one_by_one_fp32``).
    Not DNCE there: its batched update, grouped by bin as the agent's, only breaks even
    (1.02x; 0.76x with the dense masked product, which does 1.66x the agent's work), so its
    seeds update one by one and equal their single runs bit for bit. One fp32 seed is never
    batched under 'auto': its agent's update is the reference algorithm.
    """
    if setting == 'off':
        return False
    if setting == 'on':
        return True
    if setting != 'auto':
        raise ValueError(f"seed_batching must be 'auto', 'on' or 'off', got {setting!r}")
    if precision == 'bf16':
        return True
    if seeds < 2:
        return False
    return device.type != 'cpu' or family == 'cnce'


def unsupported_reason(config, spec) -> str | None:
    """Why the K agents of ``config`` cannot be batched (None: they can)."""
    from training import algorithms
    algo = algorithms.get(config.algo)
    if algo.family not in ('dnce', 'cnce'):
        return (f'algo {config.algo!r} is trained seed after seed '
                f'(batched: dnce, dnce_tc, dnce_tc1, cnce)')
    if spec.is_image:
        return 'image tasks are trained seed after seed (batched: state tasks)'
    return None


# -- the engine ---------------------------------------------------------------------------
def _linear_layers(sequential) -> list:
    return [m for m in sequential if isinstance(m, torch.nn.Linear)]


class _Placement:
    """Where a per-seed parameter lives: member ``member`` of stacked tensor ``stack``."""

    __slots__ = ('stack', 'member', 'index')

    def __init__(self, stack: torch.Tensor, member: int, index: tuple):
        self.stack, self.member, self.index = stack, member, index

    def view(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor[self.member][self.index]


class SeedBatch:
    """Update K agents (same config, different seeds) together; see the module docstring."""

    def __init__(self, agents: list, precision: str = 'fp32'):
        self.agents, self.k = list(agents), len(agents)
        first = self.agents[0]
        self.config, self.spec, self.device = first.config, first.spec, first.device
        reason = unsupported_reason(self.config, self.spec)
        if reason:
            raise ValueError(reason)
        self.family, self.consistency = first.algo.family, first.algo.consistency
        # As the agent: rows grouped by bin on a CPU, where h small GEMMs beat the dense one.
        self.grouped = self.device.type == 'cpu'
        self.dtype = _DTYPES[resolve_precision(precision, self.device)]
        self.precision = 'bf16' if self.dtype == torch.bfloat16 else 'fp32'
        self.placements: dict[torch.nn.Parameter, _Placement] = {}
        self.critic_layers = self._stack_critic()
        self.actor_layers, self.actor_head = self._stack_actor()
        lr = self.config.learning_rate
        fused = self.device.type in ('cpu', 'cuda')
        critic_params = [t for layer in self.critic_layers for t in layer]
        actor_params = [t for layer in self.actor_layers for t in layer] + list(self.actor_head)
        self.critic_optimizer = torch.optim.Adam(critic_params, lr=lr, fused=fused)
        self.actor_optimizer = torch.optim.Adam(actor_params, lr=lr, fused=fused)
        self._import_optimizer_state()
        for param, place in self.placements.items():
            param.data = place.view(place.stack.data)  # the agent's weights are the stack's

    # -- building the stacks ---------------------------------------------------------------
    def _stack(self, members: list[list[torch.Tensor]], shape: tuple) -> torch.Tensor:
        """Make a zero (len(members), *shape) parameter; ``_place`` fills its members."""
        return torch.nn.Parameter(torch.zeros((len(members), *shape), device=self.device))

    def _place(self, stack, member, param, index=None):
        index = index if index is not None else tuple(slice(0, n) for n in param.shape)
        with torch.no_grad():
            stack[member][index] = param.detach()
        self.placements[param] = _Placement(stack, member, index)

    def _stack_critic(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        sa = [_linear_layers(a.critic.sa_encoder) for a in self.agents]
        g = [_linear_layers(a.critic.g_encoder) for a in self.agents]
        members = sa + g  # members 0..K-1: sa-encoders, K..2K-1: g-encoders
        layers = []
        for i in range(len(sa[0])):
            out_dim = sa[0][i].out_features
            in_dim = max(sa[0][i].in_features, g[0][i].in_features)
            weight = self._stack(members, (out_dim, in_dim))
            bias = self._stack(members, (out_dim,))
            for m, linears in enumerate(members):
                self._place(weight, m, linears[i].weight)
                self._place(bias, m, linears[i].bias)
            layers.append((weight, bias))
        self.sa_in = sa[0][0].in_features
        self.g_in = g[0][0].in_features
        self.in_width = layers[0][0].shape[-1]
        return layers

    def _stack_actor(self):
        torsos = [_linear_layers(a.actor.torso) for a in self.agents]
        layers = []
        for i, first in enumerate(torsos[0]):
            weight = self._stack(torsos, tuple(first.weight.shape))
            bias = self._stack(torsos, tuple(first.bias.shape))
            for m, linears in enumerate(torsos):
                self._place(weight, m, linears[i].weight)
                self._place(bias, m, linears[i].bias)
            layers.append((weight, bias))
        action_dim, width = self.agents[0].actor.mean.weight.shape
        self.action_dim = action_dim
        weight = self._stack(torsos, (2 * action_dim, width))
        bias = self._stack(torsos, (2 * action_dim,))
        mean, log_std = slice(0, action_dim), slice(action_dim, 2 * action_dim)
        for m, agent in enumerate(self.agents):
            self._place(weight, m, agent.actor.mean.weight, (mean, slice(0, width)))
            self._place(bias, m, agent.actor.mean.bias, (mean,))
            self._place(weight, m, agent.actor.log_std.weight, (log_std, slice(0, width)))
            self._place(bias, m, agent.actor.log_std.bias, (log_std,))
        return layers, (weight, bias)

    def _seed_optimizers(self):
        for agent in self.agents:
            yield agent.critic_optimizer
            yield agent.actor_optimizer

    def _import_optimizer_state(self) -> None:
        """Start from the agents' own Adam state (a resumed run), or from none."""
        seeded = [opt for opt in self._seed_optimizers() if opt.state]
        if not seeded:
            return
        steps = {float(state['step']) for opt in seeded for state in opt.state.values()}
        if len(seeded) != 2 * self.k or len(steps) != 1:
            raise ValueError('seeds resumed at different update counts cannot be batched: '
                             'resume each seed on its own, or start them afresh together')
        step = steps.pop()
        for optimizer in (self.critic_optimizer, self.actor_optimizer):
            for stack in optimizer.param_groups[0]['params']:
                optimizer.state[stack] = {
                    'step': torch.tensor(step, dtype=torch.float32, device=self.device),
                    'exp_avg': torch.zeros_like(stack), 'exp_avg_sq': torch.zeros_like(stack)}
        stacked = {**self.critic_optimizer.state, **self.actor_optimizer.state}
        for opt in seeded:
            for param, state in opt.state.items():
                place = self.placements[param]
                target = stacked[place.stack]
                for key in ('exp_avg', 'exp_avg_sq'):
                    place.view(target[key]).copy_(state[key])

    def export_optimizer_state(self) -> None:
        """Give every agent's own Adam views of its seed's moments (before a checkpoint)."""
        for optimizer in (self.critic_optimizer, self.actor_optimizer):
            if not optimizer.state:
                return
        stacked = {**self.critic_optimizer.state, **self.actor_optimizer.state}
        for agent in self.agents:
            for opt in (agent.critic_optimizer, agent.actor_optimizer):
                for param in opt.param_groups[0]['params']:
                    place = self.placements[param]
                    state = stacked[place.stack]
                    opt.state[param] = {'step': state['step'].clone(),
                                        'exp_avg': place.view(state['exp_avg']),
                                        'exp_avg_sq': place.view(state['exp_avg_sq'])}

    # -- kernels ---------------------------------------------------------------------------
    def _mlp(self, x, layers, members=None, detach=False):
        """Stacked MLP (ReLU between layers) on x (M, B, in) in the compute dtype."""
        x = x.to(self.dtype)
        for i, (weight, bias) in enumerate(layers):
            if members is not None:
                # Only under no_grad or detached: the backward of a slice would zero-fill a
                # full-size gradient.
                weight, bias = weight[members], bias[members]
            if detach:
                weight, bias = weight.detach(), bias.detach()
            x = torch.baddbmm(bias.to(self.dtype)[:, None, :], x,
                              weight.to(self.dtype).transpose(1, 2))
            if i < len(layers) - 1:
                x = F.relu(x)
        return x

    def _pad(self, x: torch.Tensor) -> torch.Tensor:
        return F.pad(x, (0, self.in_width - x.shape[-1])) if x.shape[-1] < self.in_width else x

    def _tensors(self, batches: list[dict]) -> dict[str, torch.Tensor]:
        import numpy as np
        out = {}
        keys = ('state', 'action', 'offset')
        if self.consistency:
            keys += ('mid_state', 'mid_action', 'mid_offset', 'mid_valid')
        for key in keys:
            out[key] = torch.as_tensor(np.stack([b[key] for b in batches]), device=self.device)
        # Each agent's own task maps states to goals (batched tasks differ in the goal half).
        goal = np.stack([a.spec.goal_from_state(b['future_state'])
                         for a, b in zip(self.agents, batches)])
        out['goal'] = torch.as_tensor(goal, dtype=torch.float32, device=self.device)
        for key in ('state', 'action', 'mid_state', 'mid_action'):
            if key in out:
                out[key] = out[key].float()
        return out

    @staticmethod
    def _member_norms(params) -> torch.Tensor:
        """Squared gradient norm of each stacked member: (M,)."""
        # vector_norm reduces in one pass; pow(2).sum would write a gradient-sized temporary.
        norms = torch.stack([torch.linalg.vector_norm(p.grad.flatten(1), dim=1) for p in params])
        return norms.square().sum(0)

    def _consistency(self, b, bins, own_logits, g) -> torch.Tensor:
        """
        Each seed's temporal consistency loss (Eq. 14 / 18), as ``Agent._critic_dnce``.

        The target is the same goal's prediction k steps later, from the replay's recorded
        (s_{t+k}, a_{t+k}) under the current critic, without gradient.
        """
        cfg, k = self.config, self.k
        steps = b['mid_offset']
        valid = b['mid_valid'] & quantities.consistency_valid(b['offset'], steps, cfg.bins)
        shape = (cfg.bins, cfg.repr_dim)
        with torch.no_grad():
            mid = self._mlp(self._pad(torch.cat([b['mid_state'], b['mid_action']], dim=-1)),
                            self.critic_layers, slice(0, k))
            future = (mid.unflatten(-1, shape) * g.detach().unflatten(-1, shape)).sum(-1)
            target = quantities.consistency_target(future.float().flatten(0, 1),
                                                   bins.flatten(), steps.flatten(), cfg.gamma)
        return losses.temporal_consistency_loss(own_logits, target.view(k, -1), valid)

    def _own_bin_dense(self, critic_in, bins):
        """Each seed's own-bin logits (K, B, B) and goal representations, one GEMM per seed."""
        k, cfg = self.k, self.config
        out = self._mlp(critic_in, self.critic_layers)
        sa, g = out[:k], out[k:]
        # Row i's own bin of its sa representation, put back at that bin's place in an
        # otherwise zero row: its product with every goal's h*d representation is then
        # logits[i, j, H_i] (Alg. 2), one GEMM per seed, no B x B x h tensor.
        sa = sa.unflatten(-1, (cfg.bins, cfg.repr_dim))
        index = bins[..., None, None].expand(-1, -1, 1, cfg.repr_dim)
        own = sa.gather(2, index)
        masked = torch.zeros_like(sa).scatter(2, index, own)
        return torch.bmm(masked.flatten(2), g.transpose(1, 2)).float(), g

    def _own_bin_grouped(self, critic_in, bins):
        """
        ``_own_bin_dense`` with each seed's rows grouped by bin, as the agent does on a CPU.

        ``DistributionalCritic.own_bin_forward``: per bin, only that bin's repr_dim outputs of
        the sa encoder's last layer for the rows labelled with it, and their products with
        every goal's same bin: ~1/h of the dense work there, in K * h small GEMMs.
        """
        k, cfg = self.k, self.config
        hidden = F.relu(self._mlp(critic_in, self.critic_layers[:-1]))
        weight, bias = self.critic_layers[-1]
        # split/unbind, not indexing: an index's backward zero-fills a full-size gradient
        # per piece, theirs is one cat or stack.
        (sa_weight, g_weight), (sa_bias, g_bias) = weight.split(k), bias.split(k)
        sa_hidden, g_hidden = hidden.split(k)
        g = torch.baddbmm(g_bias.to(self.dtype)[:, None, :], g_hidden,
                          g_weight.to(self.dtype).transpose(1, 2))
        goals = g.unflatten(-1, (cfg.bins, cfg.repr_dim))
        out = [own_bin_grouped(features, w.to(self.dtype), b.to(self.dtype), own_goals, own_bins)
               for features, w, b, own_goals, own_bins in zip(
                   sa_hidden.unbind(0), sa_weight.unbind(0), sa_bias.unbind(0),
                   goals.unbind(0), bins.unbind(0))]
        return torch.stack(out).float(), g

    # -- one update ------------------------------------------------------------------------
    def update(self, batches: list[dict]) -> list[dict[str, float]]:
        """One critic and one actor step for every seed on its own batch; metrics per seed."""
        if len(batches) != self.k:
            raise ValueError(f'{len(batches)} batches for {self.k} seeds')
        k, cfg = self.k, self.config
        b = self._tensors(batches)
        rows = torch.arange(cfg.batch_size, device=self.device)

        # Critic: both encoders of every seed in one stacked MLP.
        sa_in = torch.cat([b['state'], b['action']], dim=-1)
        critic_in = torch.cat([self._pad(sa_in), self._pad(b['goal'])])
        if self.family == 'dnce':
            bins = quantities.bin_of_offset(b['offset'], cfg.bins)
            own_bin = self._own_bin_grouped if self.grouped else self._own_bin_dense
            logits, g = own_bin(critic_in, bins)
            critic_loss = losses.dnce_critic_loss(logits)
            if self.consistency:
                consistency = self._consistency(b, bins, logits.diagonal(dim1=1, dim2=2), g)
                critic_loss = critic_loss + cfg.consistency_weight * consistency
        else:
            out = self._mlp(critic_in, self.critic_layers)
            logits = torch.bmm(out[:k], out[k:].transpose(1, 2)).float()
            critic_loss = losses.cnce_critic_loss(logits)
        accuracy = (logits.detach().argmax(-1) == rows).float().mean(-1)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.sum().backward()  # seeds share no parameter: each gets its own gradient
        member = self._member_norms(self.critic_optimizer.param_groups[0]['params'])
        critic_norm = (member[:k] + member[k:]).sqrt()
        self.critic_optimizer.step()

        # Actor: each seed's random-goal swap and noise from its own generator, in the order
        # a single agent draws them.
        swaps, noises = [], []
        for agent in self.agents:
            swaps.append(torch.rand(cfg.batch_size, generator=agent.generator)
                         < cfg.actor_random_goal_ratio)
            noises.append(torch.randn((cfg.batch_size, self.action_dim),
                                      generator=agent.generator))
        swap = torch.stack(swaps).to(self.device)
        noise = torch.stack(noises).to(self.device)
        goal = torch.where(swap[..., None], b['goal'].roll(1, dims=1), b['goal'])
        features = F.relu(self._mlp(torch.cat([b['state'], goal], dim=-1), self.actor_layers))
        weight, bias = self.actor_head
        head = torch.baddbmm(bias.to(self.dtype)[:, None, :], features,
                             weight.to(self.dtype).transpose(1, 2)).float()
        mean, log_std = head[..., :self.action_dim], head[..., self.action_dim:]
        action, log_prob = squashed_gaussian(mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX),
                                             noise)
        with torch.no_grad():
            g = self._mlp(self._pad(goal), self.critic_layers, slice(k, 2 * k)).float()
        sa = self._mlp(self._pad(torch.cat([b['state'], action], dim=-1)), self.critic_layers,
                       slice(0, k), detach=True).float()
        shape = (cfg.bins if self.family == 'dnce' else 1, cfg.repr_dim)
        diagonal = (sa.unflatten(-1, shape) * g.unflatten(-1, shape)).sum(-1)
        score = (quantities.log_q(diagonal, cfg.gamma) if self.family == 'dnce'
                 else diagonal[..., 0])
        actor_loss = losses.goal_conditioned_actor_loss(score, log_prob, cfg.alpha)
        params = self.actor_optimizer.param_groups[0]['params']
        self.actor_optimizer.zero_grad(set_to_none=True)
        # backward (not autograd.grad): gradients in the parameters' layout, which the fused
        # Adam kernel assumes.
        actor_loss.sum().backward(inputs=params)
        actor_norm = self._member_norms(params).sqrt()
        self.actor_optimizer.step()

        for agent in self.agents:
            agent.updates += 1
        names = ['critic_loss', 'critic_accuracy', 'critic_grad_norm', 'actor_loss',
                 'entropy', 'actor_grad_norm']
        values = [critic_loss.detach(), accuracy, critic_norm, actor_loss.detach(),
                  -log_prob.detach().mean(-1), actor_norm]
        if self.consistency:
            names.append('consistency_loss')
            values.append(consistency.detach())
        values = torch.stack(values).cpu().tolist()
        return [{name: values[i][s] for i, name in enumerate(names)} for s in range(k)]
