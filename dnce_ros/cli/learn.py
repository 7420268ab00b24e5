"""``dnce learn``: train through ROS, with sim_bridge + policy_node robots and learner_node."""
from __future__ import annotations

import json

from dnce_ros.cli.common import add_log_options, err, log_bounds


def add_parser(sub) -> None:
    p = sub.add_parser('learn', help='train through ROS: sim_bridge + policy_node robots and '
                       'learner_node as processes (launch-free)')
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--robots', type=int, default=4, help='sim_bridge + policy_node pairs')
    p.add_argument('--steps', type=int, default=20_000, help='total environment steps')
    p.add_argument('--config', default='', help='YAML hyper-parameters (config/dnce.yaml)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', default='runs/learn', help='output directory (must be new)')
    p.add_argument('--eval-every', type=int, default=None)
    p.add_argument('--eval-episodes', type=int, default=None)
    p.add_argument('--set', action='append', metavar='KEY=VALUE', default=[],
                   help='learner parameter overriding the config, e.g. --set min_replay=1000 '
                   '--set hidden=[128,128] (repeatable)')
    p.add_argument('--record', default='', metavar='DIR', help='also record a bag here')
    p.add_argument('--storage', default='mcap', choices=['mcap', 'sqlite3'])
    p.add_argument('--until', type=float, default=None, metavar='SUCCESS',
                   help='stop once an evaluation reaches this success rate')
    p.add_argument('--log-dir', default=None, help="each node's output (default OUT/logs)")
    add_log_options(p)
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=run)


def _overrides(items) -> dict:
    import yaml

    from training.config import coerce, ros_fields
    keys = [name for name, _, _ in ros_fields()]
    out = {}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep or key not in keys:
            raise ValueError(f'--set expects KEY=VALUE with KEY one of {", ".join(keys)}, '
                             f'got {item!r}')
        out[key] = coerce(key, yaml.safe_load(value))  # a DOUBLE parameter needs a float
    return out


def run(args) -> int:
    from tqdm import tqdm

    from dnce_ros.orchestration.learn import run_learning
    from dnce_ros.orchestration.processes import ChildDied
    try:
        overrides = _overrides(args.set)
    except ValueError as exc:
        err('learn', str(exc))
        return 2
    bar = tqdm(total=args.steps, unit='step', disable=args.quiet, mininterval=2.0,
               desc=f'learn {args.task} x{args.robots}')

    def show(status):
        if status:
            bar.n = min(status.get('env_steps', 0), args.steps)
            last = status.get('last_eval') or {}
            bar.set_postfix(updates=status.get('updates'), success=last.get('eval_success'))
            bar.refresh()
    try:
        summary = run_learning(args.task, args.robots, args.steps, args.out, args.config,
                               args.seed, args.eval_every, args.eval_episodes, overrides,
                               args.record, args.storage, args.log_dir, args.until,
                               progress=show, **log_bounds(args))
    except (ChildDied, TimeoutError, FileExistsError) as exc:
        bar.close()
        err('learn', str(exc))
        return 1
    bar.close()
    print(json.dumps(summary))
    learner_code = next((c for n, c in summary['exit_codes'].items()
                         if n.startswith('learner_node')), 0)
    return 0 if learner_code in (0, None) else 1
