"""
The registry of algorithms: every name ``TrainConfig.algo`` accepts, and what each needs.

``TrainConfig.validate`` calls ``validate_config`` so a bad combination is refused when the
configuration is read, with a message that lists the valid values, instead of deep inside
an update. This module imports nothing heavy, so a config can be checked without torch.
"""
from __future__ import annotations

import dataclasses


# HER's normaliser (Andrychowicz et al. 2017; the baselines' her defaults): std floored at
# 0.01, normalised inputs clipped to +-5. Here, not in training.networks, so the policy
# node's numpy actor reads them without importing torch.
INPUT_NORM_EPS, INPUT_NORM_CLIP = 0.01, 5.0
# The learned entropy coefficient of image tasks aims at this entropy (official contrastive RL
# code).
TARGET_ENTROPY = 0.0


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    summary: str
    # The critic has ``config.bins`` outputs (h >= 2: the last one is the catch-all);
    # single-output algorithms ignore ``bins``.
    distributional: bool = False
    # Temporal consistency regulariser of App. C: '' (none), 'one_step' (Eq. 14, k = 1) or
    # 'multi_step' (Eq. 18, 1 <= k < min(H, h)), mixed in with ``consistency_weight``.
    consistency: str = ''
    # TD learning from s_{t+1}: twin critics and an EMA target critic (rate ``tau``).
    temporal_difference: bool = False
    # The algorithm whose critic loss and actor score this one reuses (dnce_tc: dnce's, plus
    # the regulariser); '' for itself.
    base: str = ''
    # The critic's network: 'inner_product' (Alg. 2's sa- and g-encoders, ``bins`` logits),
    # 'mlp' (one MLP Q(s, a, g) per twin, TD3's critic) or '' (none: GCSL).
    critic: str = 'inner_product'
    # How the actor learns: 'sac' (maximise the critic's score of a sampled action, minus
    # alpha log pi), 'deterministic' (TD3: maximise Q1 at the policy mode tanh(mean)) or
    # 'supervised' (GCSL: the likelihood of the replay's own actions).
    actor: str = 'sac'
    # Updates per actor step; targets (critic and actor) move on actor steps only (TD3's
    # delayed policy updates). 1: every update.
    policy_delay: int = 1
    # Law of the relabelled future offset dt: 'geometric' (P(dt) ~ gamma^dt, the official
    # contrastive RL code) or 'uniform' (every later step of the episode alike: HER's
    # 'future' strategy, GCSL).
    hindsight: str = 'geometric'
    # The critic learns the sparse reward 1[s_{t+1} reaches g] by the task's success rule
    # (``TaskSpec.goal_reached``), which needs goal positions: state tasks only.
    success_reward: bool = False
    # HER's running mean/std normaliser of [state, goal] in front of actor and critic
    # (``networks.InputNormalizer``), fitted to the relabelled training batches.
    input_normalizer: bool = False
    # The functions that train it, by the name they are defined under: its critic step and
    # the score its actor maximises, in ``training.steps``, or the NCE family's in
    # ``training.engine`` (``Engine._critic_loss``, ``Engine._actor_loss``). '' for none.
    critic_step: str = ''
    actor_score: str = ''

    @property
    def family(self) -> str:
        return self.base or self.name

    @property
    def batch_keys(self) -> frozenset[str]:
        """Keys a batch needs beyond ``EpisodeReplay.sample``'s (``Agent.sample_batch``)."""
        keys = {'next_state'} if self.temporal_difference else set()
        if self.consistency:
            keys |= {'mid_state', 'mid_action', 'mid_offset', 'mid_valid'}
        return frozenset(keys)


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (
    Algorithm('dnce', 'Distributional NCE: binary NCE per bin with a catch-all (Alg. 1, Eq. 3, '
              '10)', distributional=True,
              critic_step='Engine._critic_loss', actor_score='Engine._actor_loss'),
    Algorithm('dnce_tc', 'Distributional NCE + multi-step temporal consistency (Eq. 18, '
              'App. C.1)', distributional=True, consistency='multi_step', base='dnce',
              critic_step='Engine._critic_loss', actor_score='Engine._actor_loss'),
    Algorithm('dnce_tc1', 'Distributional NCE + 1-step temporal consistency (Eq. 14)',
              distributional=True, consistency='one_step', base='dnce',
              critic_step='Engine._critic_loss', actor_score='Engine._actor_loss'),
    Algorithm('cnce', 'Contrastive NCE (Eysenbach et al. 2022): one bin, sigmoid BCE over the '
              'B x B logits', critic_step='Engine._critic_loss', actor_score='Engine._actor_loss'),
    Algorithm('c_learning', 'C-learning (Eysenbach et al. 2020): TD classifier, twin Q, EMA '
              'target, clipped importance weights', temporal_difference=True,
              critic_step='critic_c_learning', actor_score='score_twin_min'),
    Algorithm('mc_regression', 'Monte Carlo distance regression (Sec. 4): regress the steps to '
              'the relabelled goal, act by minimising it', critic_step='critic_mc_regression',
              actor_score='score_minus_regressed_distance'),
    Algorithm('mc_regression_norm', "MC regression with HER's running mean/std normaliser of "
              '[state, goal] in front of actor and critic: the setup under which its distance '
              'is fit to act on (docs/experiments/mc_regression_probe)', base='mc_regression',
              input_normalizer=True, critic_step='critic_mc_regression',
              actor_score='score_minus_regressed_distance'),
    Algorithm('distance_classifier', 'Distance classifier (Sec. 4.3): softmax over the bins, '
              'act by the expected distance', distributional=True,
              critic_step='critic_distance_classifier', actor_score='score_minus_expected_bin'),
    Algorithm('distance_classifier_norm', "The distance classifier with HER's normaliser of "
              '[state, goal] in front of actor and critic, as mc_regression_norm',
              base='distance_classifier', distributional=True, input_normalizer=True,
              critic_step='critic_distance_classifier', actor_score='score_minus_expected_bin'),
    Algorithm('ensemble', 'Last-layer ensemble (App. D.3): the distributional critic trained '
              'with the contrastive NCE loss in every bin', distributional=True,
              critic_step='critic_ensemble', actor_score='score_mean_of_heads'),
    Algorithm('td3_her', 'TD3 + HER (App. D.1, Fig. 6; Fujimoto et al. 2018, Andrychowicz et '
              'al. 2017): twin MLP Q critics on the sparse success reward, EMA targets, '
              'deterministic actor with delayed updates, HER future goals (ratio 0.8), '
              "HER's observation normaliser, action penalty and random actions",
              temporal_difference=True, critic='mlp', actor='deterministic', policy_delay=2,
              hindsight='uniform', success_reward=True, input_normalizer=True,
              critic_step='critic_td3_her', actor_score='score_q1'),
    Algorithm('gcsl', 'GCSL (App. D.1, Figs. 6-7; Ghosh et al. 2019): maximum likelihood of '
              'the replay\'s action for a later state of its episode as the goal; no critic',
              critic='', actor='supervised', hindsight='uniform'),
)}


def get(name: str) -> Algorithm:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f'unknown algo {name!r}; valid values: '
                         f'{", ".join(ALGORITHMS)}') from None


def validate_config(config) -> None:
    """Refuse algorithm settings that cannot work, saying which values would."""
    algo = get(config.algo)
    if algo.distributional and config.bins < 2:
        raise ValueError(f'algo {algo.name!r} needs bins >= 2 (the last bin is the catch-all, '
                         f'Eq. 10), got bins={config.bins}; for a single-bin critic use algo '
                         f"'cnce'")
    consistent = [a.name for a in ALGORITHMS.values() if a.consistency]
    if config.consistency_weight < 0:
        raise ValueError(f'consistency_weight must be >= 0, got {config.consistency_weight}')
    if config.consistency_weight > 0 and not algo.consistency:
        raise ValueError(f'consistency_weight={config.consistency_weight} needs a distributional '
                         f'critic trained with temporal consistency, i.e. algo one of '
                         f'{", ".join(consistent)}; algo {algo.name!r} has none (set '
                         f'consistency_weight: 0)')
    if algo.consistency and config.consistency_weight <= 0:
        raise ValueError(f'algo {algo.name!r} mixes in the consistency loss with '
                         f'consistency_weight > 0 (e.g. 1.0), got {config.consistency_weight}; '
                         f"without it use algo 'dnce'")
    if algo.success_reward:
        from sim_bridge.tasks import SPECS  # the registry of specs: numpy only, no simulator
        spec = SPECS.get(config.task)
        if spec is not None and spec.is_image:
            raise ValueError(f'algo {algo.name!r} rewards reaching the goal by the task\'s '
                             f'success rule, which needs goal positions; {config.task} is an '
                             f'image task (use {spec.vector_task}, or a reward-free algo)')
    if not 0.0 < config.tau <= 1.0:
        raise ValueError(f'tau must be in (0, 1], got {config.tau}')
    if config.alpha < 0:
        raise ValueError(f'alpha must be >= 0, got {config.alpha}')
