"""Critic and actor networks of the paper (App. E, Alg. 2), for state and image tasks."""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from training.algorithms import INPUT_NORM_CLIP, INPUT_NORM_EPS
from training.own_bin import own_bin_head


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class AtariTorso(nn.Module):
    """
    The Atari CNN (Mnih et al. 2015; paper App. E): 32 8x8/4, 64 4x4/2, 64 3x3/1, ReLU.

    Takes images (B, H, W, C) or flattened (B, H*W*C) with values in [0, 255] (uint8 or
    float) and returns flat features (B, ``out_dim``); the dense layers that follow are the
    MLPs of the critic and actor, as in the official code (acme's AtariTorso + MLP).
    """

    def __init__(self, image_shape: tuple[int, int, int]):
        super().__init__()
        self.image_shape = tuple(int(v) for v in image_shape)
        height, width, channels = self.image_shape
        self.convs = nn.Sequential(
            nn.Conv2d(channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten())
        with torch.no_grad():
            self.out_dim = self.convs(torch.zeros(1, channels, height, width)).shape[1]
        # True: the convolutions run in bfloat16 (their GEMMs are large enough for AMX and
        # tensor cores); weights stay fp32 and the features come out fp32.
        self.bf16 = False

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.reshape(-1, *self.image_shape).permute(0, 3, 1, 2)
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            return self.convs(x.float() / 255.0).float()


class DistributionalCritic(nn.Module):
    """
    Alg. 2: sa- and g-encoders whose per-bin inner products are the classifier logits.

    ``logits[i, j, k]`` is the logit that goal ``j`` is reached exactly ``k+1`` steps after
    ``(s_i, a_i)`` (the last bin: after ``h`` or more steps). ``bins=1`` is the contrastive NCE
    critic. ``image_shape`` (H, W, C) puts one Atari CNN, shared by states and goals as in the
    official code, in front of both encoders; states and goals are then flattened images.
    """

    def __init__(self, state_dim: int, action_dim: int, goal_dim: int, bins: int,
                 repr_dim: int = 64, hidden: tuple[int, ...] = (256, 256),
                 image_shape: tuple[int, int, int] | None = None,
                 normalize_input: bool = False):
        super().__init__()
        self.bins, self.repr_dim, self.state_dim = bins, repr_dim, state_dim
        if image_shape is not None:
            self.cnn = AtariTorso(image_shape)
            state_dim = goal_dim = self.cnn.out_dim
        elif normalize_input:   # of [state, goal], as TwinQ's; state vectors only
            self.input_norm = InputNormalizer(state_dim + goal_dim)
        self.sa_encoder = mlp(state_dim + action_dim, hidden, repr_dim * bins)
        self.g_encoder = mlp(goal_dim, hidden, repr_dim * bins)

    def _features(self, x: torch.Tensor, start: int) -> torch.Tensor:
        """
        Return the encoders' input: CNN features of images, or the coordinates.

        Coordinates from ``start`` of [state, goal] (0 for states, state_dim for goals),
        normalised when the critic has a normaliser.
        """
        if hasattr(self, 'cnn'):
            return self.cnn(x)
        return self.input_norm(x, start) if hasattr(self, 'input_norm') else x

    def encode_sa(self, state, action):
        sa = self.sa_encoder(torch.cat([self._features(state, 0), action], dim=-1))
        return sa.view(-1, self.bins, self.repr_dim)

    def encode_g(self, goal):
        g = self.g_encoder(self._features(goal, self.state_dim))
        return g.view(-1, self.bins, self.repr_dim)

    def encode(self, state, action, goal):
        """Representations (batch, h, repr_dim) of state-action pairs and of goals."""
        return self.encode_sa(state, action), self.encode_g(goal)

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
        ``pairwise_logits(sa, g)[..., i, j, bins[..., i]]`` for all i, j, as one dense matmul.

        Row i's representation is zeroed outside its own bin, so the flat (h * repr_dim) inner
        product with every goal picks exactly bin ``bins[i]``: the B x B x h tensor of Alg. 2
        is never formed, and the work is one GEMM instead of h small batched ones. Leading
        dimensions (seeds side by side) give one (B, B) matrix each.
        """
        one_hot = F.one_hot(bins, sa_repr.shape[-2]).to(sa_repr.dtype)
        masked = (sa_repr * one_hot[..., None]).flatten(-2)
        return masked @ g_repr.flatten(-2).transpose(-1, -2)

    def own_bin_forward(self, state, action, goal, bins, grouped: bool | None = None):
        """
        ``own_bin_logits`` of (s, a, g) and the goal representations, computed cheaply.

        The critic loss of DNCE needs only bin ``bins[i]`` of row i's sa representation, so on
        the CPU we group the rows by bin and compute, per bin, just that bin's 64 outputs of
        the sa encoder's last layer and their products with every goal: ~1/h of the dense
        work, in h small GEMMs. A GPU does the dense masked GEMM faster than h launches, so
        ``grouped=None`` groups on the CPU only. Returns ``(own_bin (B, B), g_repr (B, h, d))``,
        equal to ``own_bin_logits`` of ``encode`` up to float rounding either way.
        """
        features = self.sa_encoder[:-1](torch.cat([self._features(state, 0), action], dim=-1))
        head = self.sa_encoder[-1]
        if not (features.device.type == 'cpu' if grouped is None else grouped):
            g_repr = self.encode_g(goal)
            sa_repr = head(features).view(-1, self.bins, self.repr_dim)
            return self.own_bin_logits(sa_repr, g_repr, bins), g_repr
        g_features = self.g_encoder[:-1](self._features(goal, self.state_dim))
        g_head = self.g_encoder[-1]
        # One stack of both heads (zero-padded to one width, as the engine stacks them).
        width = max(features.shape[-1], g_features.shape[-1])
        hidden = [F.pad(x, (0, width - x.shape[-1])) for x in (features, g_features)]
        weight = [F.pad(h.weight.T, (0, 0, 0, width - h.in_features)) for h in (head, g_head)]
        own, g_repr = own_bin_head(torch.stack(hidden), torch.stack(weight),
                                   torch.stack([head.bias, g_head.bias]), bins[None],
                                   self.repr_dim)
        return own[0], g_repr[0].view(-1, self.bins, self.repr_dim)

    def forward(self, state, action, goal):
        return self.pairwise_logits(*self.encode(state, action, goal))


class TwinCritic(nn.Module):
    """Two independent critics (the twin-Q trick of C-learning); logits stacked last."""

    def __init__(self, make_critic):
        super().__init__()
        self.q1, self.q2 = make_critic(), make_critic()

    def pairwise(self, state, action, goal) -> torch.Tensor:
        """(B, B, 2): the single-bin logits of each twin for every (row, goal) pair."""
        return torch.stack([q(state, action, goal)[..., 0] for q in (self.q1, self.q2)], -1)

    def diagonal(self, state, action, goal) -> torch.Tensor:
        """(B, 2): the matched pairs only."""
        return torch.stack([q.diagonal_logits(*q.encode(state, action, goal))[..., 0]
                            for q in (self.q1, self.q2)], -1)


class InputNormalizer(nn.Module):
    """
    HER's observation normaliser (Andrychowicz et al. 2017; the baselines' her Normalizer).

    x -> clip((x - mean) / max(std, 0.01), -5, 5) per coordinate, with the running mean and
    variance of every row ``update`` has seen. Buffers, not parameters: checkpoints carry the
    statistics, and neither the optimiser nor the EMA of the target networks touches them.
    Coordinates that never vary (a goal's unused slots) have std 0 and map to 0 x 100.
    """

    EPS, CLIP = INPUT_NORM_EPS, INPUT_NORM_CLIP

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer('count', torch.zeros((), dtype=torch.float64))
        self.register_buffer('mean', torch.zeros(dim, dtype=torch.float64))
        self.register_buffer('var', torch.ones(dim, dtype=torch.float64))

    @torch.no_grad()
    def update(self, rows: torch.Tensor) -> None:
        """Merge the statistics of ``rows`` (N, dim) into the running ones (Chan et al.)."""
        rows = rows.detach().to(torch.float64).reshape(-1, self.mean.shape[0])
        n = rows.shape[0]
        if n == 0:
            return
        mean, var = rows.mean(0), rows.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        m2 = (self.var * self.count + var * n + delta ** 2 * self.count * n / total)
        self.mean += delta * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor, start: int = 0) -> torch.Tensor:
        """Normalise ``x``, the coordinates ``start:start + x.shape[-1]`` of a row."""
        end = start + x.shape[-1]
        std = self.var[start:end].sqrt().clamp(min=self.EPS).to(x.dtype)
        return ((x - self.mean[start:end].to(x.dtype)) / std).clamp(-self.CLIP, self.CLIP)


class TwinQ(nn.Module):
    """
    TD3's twin critics Q1, Q2(s, a, g) (Fujimoto et al. 2018): two independent MLPs.

    Each reads [state, goal, action], the goal-conditioned critic input of HER (Andrychowicz
    et al. 2017), and gives one value; ``forward`` stacks the twins last, (B, 2). State tasks
    only (TD3 + HER's reward needs goal positions, ``Algorithm.success_reward``).
    """

    def __init__(self, state_dim: int, action_dim: int, goal_dim: int,
                 hidden: tuple[int, ...] = (256, 256), normalize_input: bool = False):
        super().__init__()
        self.q1 = mlp(state_dim + goal_dim + action_dim, hidden, 1)
        self.q2 = mlp(state_dim + goal_dim + action_dim, hidden, 1)
        if normalize_input:   # of [state, goal]; the action is already in [-1, 1]
            self.input_norm = InputNormalizer(state_dim + goal_dim)

    def _input(self, state, action, goal) -> torch.Tensor:
        observed = torch.cat([state, goal], dim=-1)
        if hasattr(self, 'input_norm'):
            observed = self.input_norm(observed)
        return torch.cat([observed, action], dim=-1)

    def forward(self, state, action, goal) -> torch.Tensor:
        x = self._input(state, action, goal)
        return torch.cat([self.q1(x), self.q2(x)], dim=-1)

    def q1_value(self, state, action, goal) -> torch.Tensor:
        """(B,): Q1 alone, what TD3's actor maximises."""
        return self.q1(self._input(state, action, goal))[..., 0]


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def squashed_gaussian(mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor):
    """tanh(mean + std * noise) and its log-probability (with the tanh Jacobian), last axis."""
    std = log_std.exp()
    pre_tanh = mean + std * noise
    action = torch.tanh(pre_tanh)
    gauss_log_prob = (-0.5 * ((pre_tanh - mean) / std) ** 2 - log_std
                      - 0.5 * math.log(2 * math.pi)).sum(-1)
    # log(1 - tanh(x)^2) written stably as 2 (log 2 - x - softplus(-2x)).
    log_det = (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
    return action, gauss_log_prob - log_det


class TanhGaussianActor(nn.Module):
    """
    SAC policy pi(a | s, g): a Gaussian squashed by tanh into the [-1, 1] action box.

    ``image_shape`` (H, W, C) of the state: the observation is then the state and goal images
    stacked along channels, (B, H, W, 2C) as the image tasks emit it (or that, flattened),
    and goes through an Atari CNN (as the official code) before the MLP ``torso``.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...] = (256, 256),
                 image_shape: tuple[int, int, int] | None = None,
                 normalize_input: bool = False):
        super().__init__()
        if normalize_input:   # HER's normaliser of the observation [state, goal] (TD3 + HER)
            self.input_norm = InputNormalizer(obs_dim)
        if image_shape is not None:
            height, width, channels = image_shape
            self.cnn = AtariTorso((height, width, 2 * channels))
            obs_dim = self.cnn.out_dim
        layers: list[nn.Module] = []
        width = obs_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        self.torso = nn.Sequential(*layers)
        self.mean = nn.Linear(width, action_dim)
        self.log_std = nn.Linear(width, action_dim)

    def _features(self, obs):
        if hasattr(self, 'input_norm'):
            obs = self.input_norm(obs)
        return self.cnn(obs) if hasattr(self, 'cnn') else obs

    def distribution(self, obs):
        features = self.torso(self._features(obs))
        log_std = self.log_std(features).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return self.mean(features), log_std

    def sample(self, obs, generator: torch.Generator | None = None):
        """Reparameterised action and its log-probability (with the tanh Jacobian)."""
        mean, log_std = self.distribution(obs)
        # Noise from a CPU generator, so a CUDA run draws the same numbers as a CPU run.
        noise = torch.randn(mean.shape, dtype=mean.dtype, generator=generator).to(mean.device)
        return squashed_gaussian(mean, log_std, noise)

    def mode(self, obs):
        return torch.tanh(self.distribution(obs)[0])


class LogAlpha(nn.Module):
    """The learned entropy coefficient of SAC, alpha = exp(value), for image tasks."""

    def __init__(self, initial: float = 0.0):
        super().__init__()
        self.value = nn.Parameter(torch.tensor(float(initial)))
