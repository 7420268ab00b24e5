"""
The paper's claims as named grids: tasks x algorithms x seeds, and what each run is.

An experiment is a list of cells (task, task variant, algorithm, config overrides) run for
several seeds at one env-step budget; a cell's identity (``cell_id``) names the directory its
runs share with every other experiment that has the same config.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json

from training.experiments.verdicts import Claim, ValueClaim

# Small networks for the 4- and 6-state toy MDPs: each episode has one decision (state 1),
# so a small entropy bonus (alpha) keeps both actions in the data; without it every
# algorithm's actor collapses onto whichever action it tried first (seen: DNCE trapped with
# alpha = 0, entropy -33 after 5k steps). The same settings for every algorithm.
TOY = {'hidden': (64, 64), 'repr_dim': 16, 'batch_size': 64, 'min_replay': 400,
       'replay_capacity': 20_000, 'alpha': 0.1, 'updates_per_env_step': 0.5,
       'eval_every': 1000, 'eval_episodes': 20}
# Table 1 networks and batch; fewer updates per step and an earlier start than the paper
# (1e4 random steps) so that a run fits a loaded 2-core machine.
REDUCED = {'min_replay': 2000, 'replay_capacity': 200_000, 'updates_per_env_step': 0.25,
           'eval_every': 2000, 'eval_episodes': 20}
# The manipulation grids: Table 1 as it stands, in bf16 GEMMs (fp32 master weights, losses and
# Adam) where they are native, as the shipped push policies were trained (1.8x fp32 on an AMX
# CPU, docs/RESULTS.md); fp32 on CPUs that only emulate bf16, where it is 3x slower.
MANIPULATION = {'precision': 'auto'}
# fetch_reach at a budget where the curves level off: Table 1's one update per env step and
# 10 000 random steps, evaluated often enough to tell a levelled curve (the verdict rule).
CONVERGED = {'precision': 'auto', 'eval_every': 2500, 'eval_episodes': 20}
# The algorithms of the claims first: a grid stopped early (seed-major) has them.
ALL_ALGOS = ('dnce', 'cnce', 'mc_regression', 'distance_classifier', 'c_learning', 'dnce_tc',
             'dnce_tc1', 'ensemble')


FIG11_CLAIMS = (Claim('dnce_tc1', 'dnce', 'equal', 'Fig. 11: 1-step consistency does not help'),
                Claim('dnce_tc', 'dnce', 'greater', 'Fig. 11: multi-step consistency helps'))
# App. D.2's Fig. 8 as the paper states it: critic loss nearly unchanged and critic gradients
# slightly smaller from CNCE to DNCE; DNCE's actor loss lower, its actor gradients smaller.
FIG8_CLAIMS = (
    Claim('dnce', 'cnce', 'equal', 'Fig. 8: critic loss nearly unchanged',
          measure='final_critic_loss'),
    Claim('dnce', 'cnce', 'less', 'Fig. 8: critic gradient norm slightly smaller',
          measure='final_critic_grad_norm'),
    Claim('dnce', 'cnce', 'less', 'Fig. 8: actor loss lower', measure='final_actor_loss'),
    Claim('dnce', 'cnce', 'less', 'Fig. 8: actor gradient norm smaller',
          measure='final_actor_grad_norm'))
# What the fetch_reach grids judge, at either budget.
FETCH_REACH_CLAIMS = (
    Claim('dnce', 'cnce', 'equal', 'Fig. 4: DNCE on par with CNCE'),
    Claim('dnce', 'c_learning', 'equal', 'Fig. 4: DNCE on par with C-learning'),
    Claim('mc_regression', 'random_actor', 'greater',
          'Fig. 3: MC regression succeeds at fetch_reach'),
    Claim('distance_classifier', 'random_actor', 'equal', 'Fig. 3: the distance classifier fails'),
    *FIG11_CLAIMS)


# The tasks App. D.1 names as the exception of "DNCE outperforms these baselines in all but
# the easiest tasks (fetch_reach, fetch_reach_image)".
EASIEST_TASKS = ('fetch_reach', 'fetch_reach_image')
MANIPULATION_TASKS = ('fetch_push', 'sawyer_push', 'sawyer_bin')


FIG6_CLAIMS = (
    Claim('dnce', 'td3_her', 'greater', 'Fig. 6: DNCE beats TD3+HER on the manipulation tasks',
          tasks=MANIPULATION_TASKS),
    Claim('dnce', 'td3_her', 'equal', 'Fig. 6: but not on the easiest tasks: on par',
          tasks=EASIEST_TASKS))


@dataclasses.dataclass(frozen=True)
class Cell:
    """One (task, variant, algorithm) of a grid, run for every seed."""

    task: str
    algo: str
    variant: tuple = ()        # task constructor kwargs, e.g. (('p', 0.5),)
    overrides: tuple = ()      # TrainConfig overrides as (key, value) pairs

    @property
    def variant_label(self) -> str:
        return ','.join(f'{k}={v}' for k, v in self.variant) or '-'


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A named grid and what to measure on each of its runs."""

    name: str
    figure: str
    claim: str
    cells: tuple[Cell, ...]
    steps: int                 # default env steps per run (this machine's budget)
    paper_steps: int           # the paper's budget (0: the paper trains nothing here)
    measure: str               # name of a function in MEASURES
    seeds: int = 5
    # True when the cells' overrides only shrink the budget (REDUCED): the paper-scale grid
    # drops them and runs Table 1 as it stands.
    reduced: bool = False
    # The paper's claims that the aggregate judges by the verdict rule (``verdicts``), in
    # each task panel that has both sides; b may be 'random_actor' (the measured floor).
    claims: tuple[Claim, ...] = ()
    # Claims about one measured quantity of one algorithm (``verdicts.compare_value``), in
    # every cell of that algorithm.
    value_claims: tuple[ValueClaim, ...] = ()

    def only_tasks(self, task_names) -> 'Experiment':
        """
        Return the grid of these tasks' cells only, named ``<name>-<task>+<task>``.

        A panel of a figure, for a machine that cannot run the whole grid. Its own name keeps
        its grid.json, measures and results apart from the whole grid's; the runs under
        ROOT/runs are the same and shared.
        """
        names = list(dict.fromkeys(task_names))
        known = sorted({c.task for c in self.cells})
        unknown = [t for t in names if t not in known]
        if not names or unknown:
            raise ValueError(f'experiment {self.name} has no task {", ".join(unknown) or "(none)"}'
                             f'; its tasks: {", ".join(known)}')
        cells = tuple(c for c in self.cells if c.task in names)
        return dataclasses.replace(self, name=f'{self.name}-{"+".join(names)}', cells=cells)

    def only_algos(self, algo_names) -> 'Experiment':
        """
        Return the grid of these algorithms' cells only, named ``<name>-<algo>+<algo>``.

        Some curves of a figure, on a machine that cannot run them all in one session; as
        with ``only_tasks``, the runs are shared with the whole grid, and a claim whose side
        is left out has the verdict "not run".
        """
        names = list(dict.fromkeys(algo_names))
        known = list(dict.fromkeys(c.algo for c in self.cells))
        unknown = [a for a in names if a not in known]
        if not names or unknown:
            raise ValueError(f'experiment {self.name} has no algorithm '
                             f'{", ".join(unknown) or "(none)"}; its algorithms: '
                             f'{", ".join(known)}')
        cells = tuple(c for c in self.cells if c.algo in names)
        return dataclasses.replace(self, name=f'{self.name}-{"+".join(names)}', cells=cells)

    def paper_scale(self) -> 'Experiment':
        """Return this grid at the paper's budget (Table 1 config, ``paper_steps``)."""
        cells = self.cells
        if self.reduced:
            cells = tuple(dataclasses.replace(c, overrides=()) for c in cells)
        return dataclasses.replace(self, cells=cells, steps=self.paper_steps or self.steps)


def _cells(tasks_variants, algos, overrides) -> tuple[Cell, ...]:
    items = tuple(sorted(overrides.items()))
    return tuple(Cell(task, algo, tuple(variant), items)
                 for task, variant in tasks_variants for algo in algos)


# MC regression as it learns here (docs/experiments/mc_regression_probe): HER's input
# normaliser, and an entropy bonus that keeps its actor from following the behaviour's drift.
MC_REGRESSION_NORM = Cell('fetch_reach', 'mc_regression_norm', (),
                          tuple(sorted({**CONVERGED, 'alpha': 0.5}.items())))
# The distance classifier, Sec. 4.3's other MC distance, under the same two details: whether
# its failure is the method's (the paper's claim) or the raw inputs' and narrowed actor's.
DISTANCE_CLASSIFIER_NORM = dataclasses.replace(MC_REGRESSION_NORM,
                                               algo='distance_classifier_norm')
P_GRID = (0.1, 0.5, 0.9)
EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment('prop1', 'Fig. 2 (Prop. 1)',
               'toy_trap: MC distance picks the risky a1; the optimal Q (Eq. 12, DNCE) picks '
               'a2 whenever p < gamma; regret of a1 = gamma(gamma-p)/(1-gamma) (88.1 at p=0.1)',
               _cells([('toy_trap', (('p', p),)) for p in P_GRID],
                      ('mc_regression', 'distance_classifier', 'cnce', 'dnce'), TOY),
               steps=4000, paper_steps=0, measure='prop1',
               claims=(Claim('dnce', 'mc_regression', 'greater', "Prop. 1: DNCE's policy "
                             "reaches the goal more often than MC regression's"),),
               # The closed form, recorded with every run: its CI is the value itself.
               value_claims=(ValueClaim('mc_regression', 'regret_a1_exact', 'regret_a1_exact',
                                        'Prop. 1, exact: the MC choice a1 has positive regret '
                                        'for p < gamma'),)),
    Experiment('prop2', 'Prop. 2 (Fig. 1b)',
               'toy_chain: MC regression learns d(1,2) = d(2,6) = 1 but d(1,6) = '
               '(2p^2+3(1-p))/(p^2+1-p) > 2: the triangle inequality fails',
               _cells([('toy_chain', (('p', p), ('end_at_goal', True))) for p in P_GRID],
                      ('mc_regression', 'dnce'), TOY),
               steps=2000, paper_steps=0, measure='prop2',
               value_claims=(ValueClaim('mc_regression', 'triangle_gap_exact',
                                        'triangle_gap_exact', 'Prop. 2, exact: the MC distance '
                                        'violates the triangle inequality'),
                             ValueClaim('mc_regression', 'triangle_gap', 'triangle_gap_exact',
                                        'Prop. 2: the trained MC distance violates the '
                                        'triangle inequality'))),
    Experiment('maze', 'Fig. 10',
               'maze2d_stochastic: DNCE succeeds >= 20 points more often than MC regression',
               _cells([('maze2d_stochastic', ())], ('dnce', 'mc_regression'), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='success', reduced=True,
               claims=(Claim('dnce', 'mc_regression', 'greater', 'Fig. 10: DNCE succeeds more '
                             'often than MC regression (+20 points)'),)),
    Experiment('fetch_reach_all', 'Figs. 3, 4, 11 (fetch_reach panels)',
               'fetch_reach: DNCE on par with CNCE and C-learning; MC regression succeeds at '
               'fetch_reach; the distance classifier fails',
               _cells([('fetch_reach', ())], ALL_ALGOS, REDUCED),
               steps=8000, paper_steps=1_000_000, measure='success', reduced=True,
               claims=FETCH_REACH_CLAIMS),
    Experiment('fetch_reach_converged', 'Figs. 3, 4, 6, 7, 11 (fetch_reach panels)',
               'fetch_reach_all at 3e4 env steps with one update per step (Table 1), plus '
               'TD3+HER and GCSL: the budget at which the baselines can be judged',
               _cells([('fetch_reach', ())], ALL_ALGOS + ('td3_her', 'gcsl'), CONVERGED)
               + (MC_REGRESSION_NORM, DISTANCE_CLASSIFIER_NORM),
               steps=30_000, paper_steps=1_000_000, measure='success',
               claims=FETCH_REACH_CLAIMS + FIG6_CLAIMS[1:]
               + (Claim('dnce', 'gcsl', 'greater', 'Fig. 7: DNCE beats GCSL'),
                  Claim('mc_regression_norm', 'random_actor', 'greater',
                        "Fig. 3: MC regression succeeds at fetch_reach (ours: with HER's "
                        'normaliser and alpha = 0.5)'),
                  Claim('distance_classifier_norm', 'random_actor', 'equal',
                        "Fig. 3: the distance classifier fails (ours: with HER's normaliser "
                        'and alpha = 0.5)'))),
    Experiment('predictions', 'Figs. 5, 13',
               'Eq. 6-normalised DNCE predictions peak at the true offset (clear diagonal in '
               'the confusion matrix over 1000 states); reliability and ECE are ours',
               _cells([('fetch_reach', ()), ('maze2d_stochastic', ())], ('dnce',), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='predictions', reduced=True,
               value_claims=(ValueClaim('dnce', 'gap5_argmax_is_5', text='Fig. 5: pairs 5 '
                                        'steps apart peak at exactly 5 steps'),
                             ValueClaim('dnce', 'gap10_argmax_is_10', text='Fig. 5: pairs 10 '
                                        'steps apart peak at exactly 10 steps'))),
    Experiment('optimisation', 'Fig. 8',
               'actor and critic losses and gradient norms of CNCE and DNCE stay stable',
               _cells([('fetch_reach', ())], ('cnce', 'dnce'), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='optimisation', reduced=True,
               claims=FIG8_CLAIMS),
    # The manipulation figures: Table 1 as it stands (1e4 random steps, one update per
    # step). ``steps`` is the least budget at which the paper's claims can be judged; even that
    # is hours of a GPU per cell, so on a 2-core machine these run as resumable segments.
    Experiment('fig3', 'Fig. 3',
               'fetch_push, sawyer_push: DNCE succeeds where the MC distance methods '
               '(mc_regression, distance_classifier) fail',
               _cells([('fetch_push', ()), ('sawyer_push', ())],
                      ('dnce', 'mc_regression', 'distance_classifier'), MANIPULATION),
               steps=200_000, paper_steps=1_000_000, measure='success',
               claims=(Claim('dnce', 'mc_regression', 'greater'),
                       Claim('dnce', 'distance_classifier', 'greater'))),
    Experiment('fig4', 'Fig. 4',
               'DNCE beats CNCE and C-learning on fetch_push, sawyer_push, sawyer_bin; '
               'consistency reaches 60 % on fetch_push 2.8e5 steps sooner and adds +16 % / '
               '+13 % asymptotic success on sawyer_push / sawyer_bin',
               _cells([('fetch_push', ()), ('sawyer_push', ()), ('sawyer_bin', ())],
                      ('dnce', 'dnce_tc', 'cnce', 'c_learning'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success',
               claims=(Claim('dnce', 'cnce', 'greater'), Claim('dnce', 'c_learning', 'greater'),
                       Claim('dnce_tc', 'dnce', 'greater'))),
    Experiment('fig6', 'Fig. 6 (App. D.1)',
               'DNCE beats TD3+HER on all but the easiest task (fetch_reach)',
               _cells([(t, ()) for t in ('fetch_reach', 'fetch_push', 'sawyer_push',
                                         'sawyer_bin')], ('dnce', 'td3_her'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success',
               claims=FIG6_CLAIMS),
    Experiment('fig7', 'Fig. 7 (App. D.1)',
               'DNCE beats goal-conditioned supervised learning (GCSL) on most tasks',
               _cells([(t, ()) for t in ('fetch_reach', 'fetch_push', 'sawyer_push',
                                         'sawyer_bin')], ('dnce', 'gcsl'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success',
               # "in a majority of the tasks": judged task by task, the majority counted over
               # the panels' verdicts.
               claims=(Claim('dnce', 'gcsl', 'greater', 'Fig. 7: DNCE beats GCSL'),)),
    Experiment('fig9', 'Fig. 9',
               'fetch_push: the last-layer ensemble is +10 % over CNCE, DNCE +7 % over the '
               'ensemble, DNCE + consistency +15 % over the ensemble',
               _cells([('fetch_push', ())], ('cnce', 'ensemble', 'dnce', 'dnce_tc'),
                      MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success',
               claims=(Claim('ensemble', 'cnce', 'greater'), Claim('dnce', 'ensemble', 'greater'),
                       Claim('dnce_tc', 'ensemble', 'greater'))),
    Experiment('fig11', 'Fig. 11',
               '1-step consistency (Eq. 14) does not help, multi-step (Eq. 18) does',
               _cells([('fetch_push', ()), ('sawyer_push', ())],
                      ('dnce', 'dnce_tc1', 'dnce_tc'), MANIPULATION),
               steps=500_000, paper_steps=1_000_000, measure='success',
               claims=FIG11_CLAIMS),
    Experiment('fig12', 'Fig. 12',
               'sawyer_push: 11, 21, 51 or 101 bins perform alike',
               tuple(Cell('sawyer_push', 'dnce', (),
                          tuple(sorted({'bins': h, **MANIPULATION}.items())))
                     for h in (11, 21, 51, 101)),
               steps=200_000, paper_steps=1_000_000, measure='success'),
    Experiment('offsets', 'ours (beyond the paper)',
               "Eq. 6 / Eq. 12 with the replay's truncated offset law instead of Geom(gamma): "
               'calibration (ECE), catch-all share of labels and of Q, Q ranking',
               _cells([('fetch_reach', ()), ('maze2d_stochastic', ())], ('dnce',), REDUCED),
               steps=8000, paper_steps=1_000_000, measure='offsets', reduced=True),
)}


def unknown_experiment_message(name: str) -> str:
    return f'unknown experiment {name!r}; valid experiments: {", ".join(EXPERIMENTS)}'


def get(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise KeyError(unknown_experiment_message(name))
    return EXPERIMENTS[name]


# -- run identity ----------------------------------------------------------------------------
def run_config(cell: Cell, seed: int, steps: int):
    """Return the TrainConfig of one run of ``cell``."""
    from sim_bridge import tasks
    from training.config import TrainConfig
    values = dict(cell.overrides)
    if 'hidden' in values:
        values['hidden'] = tuple(values['hidden'])
    config = TrainConfig(task=tasks.variant_name(cell.task, cell.variant), algo=cell.algo,
                         seed=seed, total_env_steps=int(steps), **values)
    config.validate()
    return config


def cell_id(cell: Cell, steps: int) -> str:
    """Directory name of a cell's runs: the same config shares runs across experiments."""
    key = json.dumps({'task': cell.task, 'algo': cell.algo, 'variant': list(cell.variant),
                      'overrides': [[k, list(v) if isinstance(v, tuple) else v]
                                    for k, v in cell.overrides], 'steps': int(steps)},
                     sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:8]
    variant = ''.join(f'_{k}{v}' for k, v in cell.variant)
    return f'{cell.task}{variant}-{cell.algo}-{digest}'
