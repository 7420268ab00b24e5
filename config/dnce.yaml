# Training hyper-parameters (paper Table 1 and the official contrastive RL defaults).
# `dnce train --config FILE` reads a file like this one; command-line flags override it.
algo: dnce
bins: 21                      # h, the last bin is the catch-all (Eq. 10-11)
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
consistency_weight: 0.0       # temporal consistency (Eq. 18); 0 disables it
eval_every: 5000              # env steps between evaluations
eval_episodes: 20
