# Training hyper-parameters, written by `python -m training.config --yaml` from
# TrainConfig (training/config.py), the one source of every field, its help and
# its range. `dnce train --config FILE` reads a file like this one; flags override
# it; learner_node takes each field (but task, total_env_steps) as a parameter.

# Algorithm: dnce | dnce_tc (multi-step consistency, Eq. 18) | dnce_tc1 (1-step, Eq. 14) |
# cnce | c_learning | mc_regression | mc_regression_norm (with HER's input normaliser) |
# distance_classifier | distance_classifier_norm | ensemble | td3_her | gcsl (App. D.1
# baselines) (training/algorithms.py, which validates the name).
algo: dnce

# Seed of networks, replay sampling and envs.
seed: 0

# h, the number of critic bins; the last is the catch-all (Eq. 10-11).
bins: 21

# Batch size; negatives come from the other rows.
batch_size: 256

# Adam learning rate, betas (0.9, 0.999).
learning_rate: 0.0003

# Discount of the future-state distribution.
gamma: 0.99

# EMA rate of target networks (TD baselines only).
tau: 0.005

# Hidden layer widths of the policy and critic encoders.
hidden: [256, 256]

# Critic representation size; the output is repr_dim x h.
repr_dim: 64

# Share of actor goals replaced by other rows' goals.
actor_random_goal_ratio: 0.5

# Replay capacity in transitions.
replay_capacity: 1000000

# Transitions collected (random actions) before the first update.
min_replay: 10000

# Parallel actors (envs stepped in lockstep).
num_envs: 4

# Gradient updates per environment step.
updates_per_env_step: 1.0

# Entropy coefficient; 0 for state tasks.
alpha: 0.0

# Temporal consistency weight; null = 1.0 for dnce_tc/dnce_tc1, else 0.
consistency_weight: null

# Updates between reads of the losses, gradient norms and accuracy (logs, TensorBoard, the
# stop on a non-finite loss); 1 reads every update.
metrics_every: 10

# Environment steps between evaluations.
eval_every: 5000

# Episodes per evaluation (0 = no evaluation).
eval_episodes: 20
