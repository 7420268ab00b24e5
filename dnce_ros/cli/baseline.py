"""``dnce baseline``: what a user would pick instead, trained on the same tasks and seeds."""
from __future__ import annotations

import json
from pathlib import Path

from dnce_ros.cli.common import err

BASELINES = ('sb3_sac_her',)


def add_parser(sub) -> None:
    p = sub.add_parser('baseline', help='train a reference method (Stable-Baselines3 SAC + '
                       'HER) with the evaluation of dnce train, for side-by-side curves')
    p.add_argument('name', choices=BASELINES)
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--steps', type=int, default=20_000, help='environment steps per seed')
    p.add_argument('--seeds', type=int, nargs='+', default=[0])
    p.add_argument('--out', default='runs/baseline', help='OUT/seed_<k>/ per seed')
    p.add_argument('--eval-every', type=int, default=1000)
    p.add_argument('--eval-episodes', type=int, default=50)
    p.add_argument('--threads', type=int, default=1, help='torch CPU threads')
    p.set_defaults(func=run)


def run(args) -> int:
    from sim_bridge import tasks
    try:
        tasks.get_spec(args.task)
    except KeyError as exc:
        err('baseline', exc.args[0])
        return 2
    if len(set(args.seeds)) != len(args.seeds):
        err('baseline', f'--seeds has duplicates: {args.seeds}')
        return 2
    try:
        from training.sb3_her import train_sac_her
    except ImportError as exc:
        err('baseline', f'{exc}; install the pinned stable-baselines3 (requirements.txt)')
        return 2
    summaries = []
    for seed in args.seeds:
        try:
            summaries.append(train_sac_her(args.task, args.steps, seed,
                                           Path(args.out) / f'seed_{seed}', args.eval_every,
                                           args.eval_episodes, threads=args.threads))
        except ValueError as exc:
            err('baseline', str(exc))
            return 2
    print(json.dumps(summaries))
    return 0
