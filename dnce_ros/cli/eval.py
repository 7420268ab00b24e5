"""``dnce eval``: evaluate a checkpoint's policy mode on a task, without ROS."""
from __future__ import annotations

import json

from dnce_ros.cli.common import err


def add_parser(sub) -> None:
    p = sub.add_parser('eval', help='evaluate a checkpoint with the policy mode (no ROS)')
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--checkpoint', default='')
    p.add_argument('--episodes', type=int, default=50)
    p.add_argument('--seed', type=int, default=12345)
    p.set_defaults(func=run)


def run(args) -> int:
    from dnce_ros.control.policy import default_checkpoint, load_actor
    from sim_bridge import tasks
    from training.checkpoint import CheckpointError
    from training.evaluation import evaluate
    try:
        spec = tasks.get_spec(args.task)
        actor = load_actor(args.checkpoint or default_checkpoint(args.task), spec, 'cpu')
    except (KeyError, CheckpointError) as exc:
        err('eval', exc.args[0])
        return 2
    result = evaluate(tasks.make(args.task), lambda o: actor(o, True), args.episodes, args.seed)
    print(json.dumps({'task': args.task, 'episodes': args.episodes, **result}))
    return 0
