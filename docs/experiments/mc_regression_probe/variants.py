"""
MC regression on fetch_reach under setup details the paper does not state.

Usage: python variants.py VARIANT ENV_STEPS OUT_DIR [SEED [JSON_OVERRIDES]]
VARIANT is a '+'-joined subset of:
  norm     HER's running mean/std normaliser of [state, goal] in front of the critic
           (networks.InputNormalizer, as td3_her has): the gripper moves centimetres in
           coordinates of size ~1, which the regressor must resolve against targets whose
           noise is ~14 steps;
  log      regress log(steps) instead of steps (the actor still minimises it: the same order);
  penalty  HER's action penalty, 1.0 * mean(a^2) added to the actor loss (what took td3_her
           out of the corner of the action box);
  twin     a second, independently initialised regressor trained on the same batches, and
           the actor minimises the larger of the two (TD3's pessimism against the actor
           seeking where one regressor extrapolates low);
  frozen   the actor never learns (it stays the initial, near-random policy that also
           collects), so the regressor is fitted on undirected data alone; at the end the
           regressor acts greedily: at each step the action of least regressed distance
           among 512 uniform ones (Shah et al. 2021's use of a distance), 50 episodes;
  uniform  every collected action uniform in the action box (no drift of an initial policy:
           the data of a pure random walk, whose Bayes-optimal E[H | s, a, g] prefers the
           step toward g);
  explore  HER's random_eps: a collected action is uniform in the box with probability 0.3,
           else the policy's sample (data the actor cannot narrow to its drift);
  table1   nothing changed (Table 1 as `dnce train` runs it).
Each variant changes training/steps.py's MC regression functions in this process only;
`dnce train` is untouched. Prints the training-time evaluations (progress.csv in OUT_DIR).
"""
import copy
import json
import sys
import time
from pathlib import Path

import torch

import numpy as np

from sim_bridge import tasks
from training import agent as agent_module, evaluation, losses, steps
from training.config import TrainConfig
from training.networks import InputNormalizer
from training.experiments.measures import load_agent
from training.trainer import train

VARIANTS = ('table1', 'norm', 'log', 'penalty', 'twin', 'frozen', 'uniform', 'explore')


def install(parts: set[str]) -> None:
    normalizer = InputNormalizer(0)
    raw_diagonal = steps._diagonal

    def diagonal(agent, state, action, goal):
        if 'norm' in parts:
            n = state.shape[-1]
            if normalizer.mean.shape[0] != 2 * n:
                normalizer.__init__(2 * n)
            x = normalizer(torch.cat([state, goal], -1))
            state, goal = x[..., :n], x[..., n:]
        return raw_diagonal(agent, state, action, goal)

    def twin_of(agent):
        if not hasattr(agent, 'mc_twin'):
            twin = copy.deepcopy(agent.critic)
            for module in twin.modules():
                if hasattr(module, 'reset_parameters'):
                    module.reset_parameters()
            agent.mc_twin = twin
            agent.mc_twin_optimizer = torch.optim.Adam(twin.parameters(),
                                                       lr=agent.config.learning_rate)
        return agent.mc_twin

    def twin_diagonal(agent, state, action, goal):
        twin = twin_of(agent)
        if 'norm' in parts:
            n = state.shape[-1]
            x = normalizer(torch.cat([state, goal], -1))
            state, goal = x[..., :n], x[..., n:]
        return twin.diagonal_logits(*twin.encode(state, action, goal))[..., 0]

    def target_of(b):
        target = b['offset'].to(torch.float32)
        return target.log() if 'log' in parts else target

    def critic_step(agent, b):
        if 'norm' in parts:
            n = b['state'].shape[-1]
            if normalizer.mean.shape[0] != 2 * n:
                normalizer.__init__(2 * n)
            normalizer.update(torch.cat([b['state'], b['goal']], -1))
        predicted = diagonal(agent, b['state'], b['action'], b['goal'])[..., 0]
        target = target_of(b).to(predicted.dtype)
        steps_hit = (predicted.detach().exp() if 'log' in parts else predicted.detach()).round()
        hit = (steps_hit == b['offset']).float().mean().item()
        if 'twin' in parts:
            twin_of(agent)   # created before its optimiser is read
            optimizer = agent.mc_twin_optimizer
            optimizer.zero_grad(set_to_none=True)
            losses.F.mse_loss(twin_diagonal(agent, b['state'], b['action'], b['goal']),
                              target_of(b)).backward()
            optimizer.step()
        return losses.F.mse_loss(predicted, target), {'critic_accuracy': hit}

    def score(agent, state, action, goal):
        value = -diagonal(agent, state, action, goal)[..., 0]
        if 'twin' in parts:
            value = torch.minimum(value, -twin_diagonal(agent, state, action, goal))
        if 'penalty' in parts:
            # The actor loss is mean(alpha log pi - score): this adds 1.0 * mean(a^2).
            value = value - action.pow(2).mean(-1)
        return value

    steps.CRITIC_STEPS['critic_mc_regression'] = critic_step
    steps.ACTOR_SCORES['score_minus_regressed_distance'] = score
    if 'frozen' in parts:
        agent_module.Agent._actor_sac = lambda self, b: {}
    if parts & {'uniform', 'explore'}:
        policy_act = agent_module.Agent.act
        share = 1.0 if 'uniform' in parts else 0.3

        def act(self, obs, deterministic, actor=None, generator=None):
            action = policy_act(self, obs, deterministic, actor, generator)
            if deterministic:
                return action
            uniform = torch.rand(action.shape, generator=self.generator).numpy() * 2 - 1
            rows = torch.rand(action.shape[0], generator=self.generator).numpy() < share
            return np.where(rows[:, None], uniform, action).astype(action.dtype)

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
        # The loaded agent has no twin: combine frozen with norm, log only.
        print('greedy', greedy_success(load_agent(out, config), score))


if __name__ == '__main__':
    main()
