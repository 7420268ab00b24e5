"""
The learner's pieces of the ``dnce`` command.

``train --bag``, ``learn``, ``record`` and ``bench ingest``: ``cli.py`` wires them in, and
everything they need is imported only when they run.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def _err(command: str, text: str) -> None:
    print(f'dnce {command}: {text}', file=sys.stderr)


# -- dnce train --bag -----------------------------------------------------------------------
def add_train_args(p) -> None:
    p.add_argument('--bag', nargs='+', default=None, metavar='DIR',
                   help='train from rosbag2 directories (mcap or sqlite3) instead of '
                   'collecting: updates_per_env_step updates per transition beyond min_replay')
    p.add_argument('--updates', type=int, default=None,
                   help='with --bag: this many updates instead')


def train_from_bags(args, config) -> int:
    from tqdm import tqdm

    from dnce_ros.bags import BagError, episodes_from_bags
    from dnce_ros.learning import LearnerCore, NonFiniteLoss
    from sim_bridge.tasks import get_spec
    from training.checkpoint import CheckpointError
    try:
        spec = get_spec(config.task)
        episodes, reports, assembled = episodes_from_bags(args.bag, spec)
    except (KeyError, BagError) as exc:
        _err('train', exc.args[0])
        return 2
    for report in reports:
        print(report.summary(), file=sys.stderr)
    transitions = sum(e.steps for e in episodes)
    if not episodes:
        _err('train', f'no complete episode in {", ".join(args.bag)}')
        return 2
    try:
        core = LearnerCore(config, args.out, args.device, resume=args.resume)
    except CheckpointError as exc:
        _err('train', str(exc))
        return 2
    for episode in episodes:
        core.add_episode(episode.states, episode.actions)
    total = core.updates + args.updates if args.updates is not None else core.target_updates
    if args.updates is None and core.replay.num_transitions < config.min_replay:
        _err('train', f'the bags hold {transitions} transitions, fewer than min_replay='
             f'{config.min_replay}: lower --min-replay or give --updates')
        return 2
    start = time.perf_counter()
    try:
        for _ in tqdm(range(core.updates, total), disable=args.quiet, unit='update',
                      desc=f'{config.algo} {config.task} from bags', mininterval=2.0):
            core.update()
    except NonFiniteLoss as exc:
        _err('train', str(exc))
        return 1
    row = core.evaluate() if config.eval_episodes > 0 else {}
    core.save_actor()
    core.save_checkpoint()
    summary = {'task': config.task, 'algo': config.algo, 'seed': config.seed,
               'bags': [{**r.to_dict(), 'assembled': a} for r, a in zip(reports, assembled)],
               'episodes': len(episodes), 'transitions': transitions, 'updates': core.updates,
               'wall_s': round(time.perf_counter() - start, 1),
               'dropped_messages': sum(r.dropped for r in reports),
               'final_success': row.get('eval_success'), 'out': str(args.out)}
    (Path(args.out) / 'summary.json').write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0


# -- dnce learn -----------------------------------------------------------------------------
def add_subcommands(sub) -> None:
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
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=_learn)

    p = sub.add_parser('record', help='record the topics the learner needs to a rosbag2 bag')
    p.add_argument('--out', required=True, help='bag directory to create')
    p.add_argument('--storage', default='mcap', choices=['mcap', 'sqlite3'])
    p.add_argument('--robots', type=int, default=0,
                   help='0: un-namespaced topics; N: /robot_0 .. /robot_{N-1}')
    p.add_argument('--duration', type=float, default=0.0, help='seconds; 0 = until Ctrl-C')
    p.set_defaults(func=_record)


def _overrides(items) -> dict:
    import yaml

    from dnce_ros.learner_node import OVERRIDES
    out = {}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep or key not in OVERRIDES:
            raise ValueError(f'--set expects KEY=VALUE with KEY one of {", ".join(OVERRIDES)}, '
                             f'got {item!r}')
        out[key] = yaml.safe_load(value)
        if OVERRIDES[key] == OVERRIDES['learning_rate']:  # a DOUBLE parameter needs a float
            out[key] = float(out[key])
    return out


def _learn(args) -> int:
    from tqdm import tqdm

    from dnce_ros.learn import run_learning
    from dnce_ros.processes import ChildDied
    try:
        overrides = _overrides(args.set)
    except ValueError as exc:
        _err('learn', str(exc))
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
                               progress=show)
    except (ChildDied, TimeoutError, FileExistsError) as exc:
        bar.close()
        _err('learn', str(exc))
        return 1
    bar.close()
    print(json.dumps(summary))
    learner_code = next((c for n, c in summary['exit_codes'].items()
                         if n.startswith('learner_node')), 0)
    return 0 if learner_code in (0, None) else 1


def _record(args) -> int:
    import rclpy

    import os

    from dnce_ros.processes import ros_environment
    from dnce_ros.recorder import RecorderNode
    env = ros_environment()
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    rclpy.init()
    try:
        node = RecorderNode(args.out, args.storage, args.robots)
    except Exception as exc:  # noqa: BLE001 - the bag exists, bad storage
        rclpy.try_shutdown()
        _err('record', str(exc))
        return 2
    end = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        while rclpy.ok() and (end is None or time.monotonic() < end):
            rclpy.spin_once(node, timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        counts = node.close()
        node.destroy_node()
        rclpy.try_shutdown()
    print(json.dumps({'bag': args.out, 'storage': args.storage, 'messages': counts}))
    return 0


# -- dnce bench ingest ----------------------------------------------------------------------
def add_bench_args(p) -> None:
    p.add_argument('--robots', type=int, nargs='+', default=[0, 1, 2, 4],
                   help='ingest: numbers of robots, side by side (0 = updates alone)')
    p.add_argument('--seconds', type=float, default=20.0, help='ingest: measuring window')
    p.add_argument('--config', default='', help='ingest: learner hyper-parameters')


def bench_ingest(args) -> int:
    from dnce_ros.bench_ingest import print_table, run_ingest_bench
    figures = run_ingest_bench(args.task, args.robots, args.seconds, args.config)
    print_table(figures)
    print(json.dumps(figures))
    return 0
