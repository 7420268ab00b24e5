"""``dnce demo``: sim_bridge and policy_node as processes, goals sent over ROS."""
from __future__ import annotations

import json
from pathlib import Path

from dnce_ros.cli.common import err


def add_parser(sub) -> None:
    p = sub.add_parser('demo', help='sim_bridge + policy_node as processes, goals over ROS')
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--goals', type=int, default=20)
    p.add_argument('--checkpoint', default='')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--log-dir', default=None, help='write each node\'s output here')
    p.set_defaults(func=run)


def run(args) -> int:
    from dnce_ros.orchestration.demo import print_report, run_demo
    from dnce_ros.orchestration.processes import ChildDied
    try:
        report = run_demo(args.task, args.goals, args.checkpoint, args.seed,
                          Path(args.log_dir) if args.log_dir else None)
    except (ChildDied, TimeoutError) as exc:
        err('demo', str(exc))
        return 1
    print_report(report)
    print(json.dumps({k: v for k, v in report.items() if k != 'results'}))
    return 0
