# Training hyper-parameters (paper Table 1 and the official contrastive RL defaults).
# `dnce train --config FILE` reads a file like this one; command-line flags override it.
# algo: dnce | dnce_tc (multi-step consistency, Eq. 18) | dnce_tc1 (1-step, Eq. 14) | cnce |
#       c_learning | mc_regression | distance_classifier | ensemble (training/algorithms.py)
algo: dnce
bins: 21                      # h, the last bin is the catch-all (Eq. 10-11); >= 2
batch_size: 256
learning_rate: 3.0e-4         # Adam, betas (0.9, 0.999)
gamma: 0.99
tau: 0.005                    # EMA of target networks (TD baselines only)
hidden: [256, 256]            # policy and critic encoders
repr_dim: 64                  # critic output is repr_dim x h
actor_random_goal_ratio: 0.5  # share of actor goals replaced by other rows' goals
replay_capacity: 1000000
min_replay: 10000
num_envs: 4                   # parallel actors
updates_per_env_step: 1.0
alpha: 0.0                    # entropy coefficient; 0 for state tasks
consistency_weight: null      # temporal consistency weight; null = 1.0 for dnce_tc/dnce_tc1, else 0
eval_every: 5000              # env steps between evaluations
eval_episodes: 20
