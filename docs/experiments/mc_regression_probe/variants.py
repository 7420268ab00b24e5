"""
MC regression on fetch_reach under setup details the paper does not state.

Usage: python variants.py VARIANT ENV_STEPS OUT_DIR [SEED [JSON_OVERRIDES]]
VARIANT is a '+'-joined subset of:
  norm     HER's running mean/std normaliser of [state, goal] in front of the critic
           (networks.InputNormalizer, as td3_her has): the gripper moves centimetres in
           coordinates of size ~1, which the regressor must resolve against targets whose
           noise is ~14 steps;
  penalty  HER's action penalty, 1.0 * mean(a^2) added to the actor loss (what took td3_her
           out of the corner of the action box);
  frozen   the actor never learns (it stays the initial, near-random policy that also
           collects), so the regressor is fitted on undirected data alone; at the end the
           regressor acts greedily: at each step the action of least regressed distance
           among 512 uniform ones (Shah et al. 2021's use of a distance), 50 episodes;
  explore  HER's random_eps: a collected action is uniform in the box with probability 0.3,
           else the policy's sample (data the actor cannot narrow to its drift);
  table1   nothing changed (Table 1 as `dnce train` runs it).
Each variant changes training/steps.py's MC regression functions in this process only;
`dnce train` is untouched (`--algo mc_regression_norm` is the normaliser of actor and critic
as an algorithm of the registry). Prints the training-time evaluations (progress.csv in
OUT_DIR).
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sim_bridge import tasks
from training import agent as agent_module, evaluation, losses, steps
from training.config import TrainConfig
from training.experiments.measures import load_agent
from training.networks import InputNormalizer
from training.trainer import train

VARIANTS = ('table1', 'norm', 'penalty', 'frozen', 'explore')
RANDOM_ACTION_SHARE = 0.3   # HER's random_eps


def install(parts: set[str]):
    """Replace the MC regression critic step and actor score; return the score."""
    normalizer = InputNormalizer(0)
    raw_diagonal = steps._diagonal

    def normalized(state, goal):
        n = state.shape[-1]
        if normalizer.mean.shape[0] != 2 * n:
            normalizer.__init__(2 * n)
        x = normalizer(torch.cat([state, goal], -1))
        return x[..., :n], x[..., n:]

    def diagonal(agent, state, action, goal):
        if 'norm' in parts:
            state, goal = normalized(state, goal)
        return raw_diagonal(agent, state, action, goal)

    def critic_step(agent, b):
        if 'norm' in parts:
            normalized(b['state'], b['goal'])   # sized before its first update
            normalizer.update(torch.cat([b['state'], b['goal']], -1))
        predicted = diagonal(agent, b['state'], b['action'], b['goal'])[..., 0]
        hit = (predicted.detach().round() == b['offset']).float().mean().item()
        return losses.mc_regression_loss(predicted, b['offset']), {'critic_accuracy': hit}

    def score(agent, state, action, goal):
        value = -diagonal(agent, state, action, goal)[..., 0]
        if 'penalty' in parts:
            # The actor loss is mean(alpha log pi - score): this adds 1.0 * mean(a^2).
            value = value - action.pow(2).mean(-1)
        return value

    steps.CRITIC_STEPS['critic_mc_regression'] = critic_step
    steps.ACTOR_SCORES['score_minus_regressed_distance'] = score
    if 'frozen' in parts:
        agent_module.Agent._actor_sac = lambda self, b: {}
    if 'explore' in parts:
        policy_act = agent_module.Agent.act

        def act(self, obs, deterministic, actor=None, generator=None):
            action = policy_act(self, obs, deterministic, actor, generator)
            if deterministic:
                return action
            uniform = torch.rand(action.shape, generator=self.generator).numpy() * 2 - 1
            rows = torch.rand(action.shape[0], generator=self.generator).numpy()
            return np.where((rows < RANDOM_ACTION_SHARE)[:, None], uniform,
                            action).astype(action.dtype)

        agent_module.Agent.act = act
    return score


def greedy_success(agent, score, episodes: int = 50, candidates: int = 512) -> dict:
    """Act by the least regressed distance among uniform candidate actions."""
    spec, env = tasks.get_spec('fetch_reach'), tasks.make('fetch_reach')
    generator = np.random.default_rng(0)

    def act(obs):
        state = torch.tensor(spec.state_from_obs(obs[0]), dtype=torch.float32)
        goal = torch.tensor(obs[0, spec.state_dim:], dtype=torch.float32)
        actions = torch.tensor(generator.uniform(-1, 1, (candidates, spec.action_dim)),
                               dtype=torch.float32)
        with torch.no_grad():
            value = score(agent, state.expand(candidates, -1), actions,
                          goal.expand(candidates, -1))
        return actions[value.argmax()].numpy()[None]

    return evaluation.evaluate(env, act, episodes, seed=12345)


def main():
    variant, env_steps, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    seed = int(sys.argv[4]) if len(sys.argv) > 4 else 0
    parts = set(variant.split('+'))
    unknown = parts - set(VARIANTS)
    if unknown:
        sys.exit(f'unknown variant part(s) {sorted(unknown)}; choose from {VARIANTS}')
    score = install(parts)
    values = {'min_replay': 2000, 'eval_every': 2000, 'eval_episodes': 20}
    values.update(json.loads(sys.argv[5]) if len(sys.argv) > 5 else {})
    config = TrainConfig(task='fetch_reach', algo='mc_regression', seed=seed,
                         total_env_steps=env_steps, **values)
    started = time.time()
    train(config, out, progress=False)
    print(variant, 'seed', seed, 'train s', round(time.time() - started))
    for line in (out / 'progress.csv').read_text().splitlines()[1:]:
        f = line.split(',')
        print('env', f[0], 'success', f[3], 'final distance', f[5], 'critic loss', f[6])
    if 'frozen' in parts:
        print('greedy', greedy_success(load_agent(out, config), score))


if __name__ == '__main__':
    main()
