"""The ``dnce`` command: training, evaluation, the demo and benchmarks, without ROS tooling."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _train(args) -> int:
    from training.config import TrainConfig
    from training.trainer import NonFiniteLoss, train
    overrides = {'task': args.task, 'algo': args.algo, 'seed': args.seed,
                 'total_env_steps': args.steps, 'eval_every': args.eval_every,
                 'eval_episodes': args.eval_episodes, 'min_replay': args.min_replay,
                 'num_envs': args.num_envs, 'batch_size': args.batch_size}
    config_path = args.config or _default_config()
    try:
        config = TrainConfig.from_yaml(config_path, **overrides)
    except (ValueError, OSError) as exc:
        print(f'dnce train: {exc}', file=sys.stderr)
        return 2
    try:
        summary = train(config, args.out, resume=args.resume, device=args.device,
                        progress=not args.quiet)
    except (KeyError, ValueError, NonFiniteLoss) as exc:
        print(f'dnce train: {exc.args[0] if exc.args else exc}', file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


def _default_config() -> Path:
    here = Path(__file__).resolve().parent.parent / 'config' / 'dnce.yaml'
    if here.exists():
        return here
    from ament_index_python.packages import get_package_share_directory
    return Path(get_package_share_directory('dnce_ros')) / 'config' / 'dnce.yaml'


def _eval(args) -> int:
    from dnce_ros.policy import default_checkpoint, load_actor
    from sim_bridge import tasks
    from training.checkpoint import CheckpointError
    from training.evaluation import evaluate
    try:
        spec = tasks.get_spec(args.task)
        actor = load_actor(args.checkpoint or default_checkpoint(args.task), spec, 'cpu')
    except (KeyError, CheckpointError) as exc:
        print(f'dnce eval: {exc.args[0]}', file=sys.stderr)
        return 2
    result = evaluate(tasks.make(args.task), lambda o: actor(o, True), args.episodes, args.seed)
    print(json.dumps({'task': args.task, 'episodes': args.episodes, **result}))
    return 0


def _demo(args) -> int:
    from dnce_ros.demo import print_report, run_demo
    from dnce_ros.processes import ChildDied
    try:
        report = run_demo(args.task, args.goals, args.checkpoint, args.seed,
                          Path(args.log_dir) if args.log_dir else None)
    except (ChildDied, TimeoutError) as exc:
        print(f'dnce demo: {exc}', file=sys.stderr)
        return 1
    print_report(report)
    print(json.dumps({k: v for k, v in report.items() if k != 'results'}))
    return 0


def _export(args) -> int:
    from training.checkpoint import CheckpointError, export_weights
    try:
        export_weights(args.checkpoint, args.out)
    except CheckpointError as exc:
        print(f'dnce export: {exc}', file=sys.stderr)
        return 2
    print(f'wrote {args.out}')
    return 0


def _bench(args) -> int:
    if args.what == 'latency':
        from dnce_ros.bench_latency import print_table, run_latency_bench
        figures = run_latency_bench(args.task, args.rounds)
        print_table(figures)
    print(json.dumps(figures))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='dnce', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)

    p = sub.add_parser('train', help='train an algorithm on a task (no ROS)')
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--algo', default=None, help='algorithm (default from the config: dnce)')
    p.add_argument('--config', default=None, help='YAML hyper-parameters (config/dnce.yaml)')
    p.add_argument('--steps', type=int, default=None, help='total environment steps')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', default='runs/train', help='output directory')
    p.add_argument('--resume', action='store_true', help='continue from OUT/checkpoint')
    p.add_argument('--device', default='auto', help="'auto' (CUDA when present), 'cpu', 'cuda'")
    p.add_argument('--eval-every', type=int, default=None)
    p.add_argument('--eval-episodes', type=int, default=None)
    p.add_argument('--min-replay', type=int, default=None)
    p.add_argument('--num-envs', type=int, default=None)
    p.add_argument('--batch-size', type=int, default=None)
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=_train)

    p = sub.add_parser('eval', help='evaluate a checkpoint with the policy mode (no ROS)')
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--checkpoint', default='')
    p.add_argument('--episodes', type=int, default=50)
    p.add_argument('--seed', type=int, default=12345)
    p.set_defaults(func=_eval)

    p = sub.add_parser('demo', help='sim_bridge + policy_node as processes, goals over ROS')
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--goals', type=int, default=20)
    p.add_argument('--checkpoint', default='')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--log-dir', default=None, help='write each node\'s output here')
    p.set_defaults(func=_demo)

    p = sub.add_parser('export', help='copy a checkpoint without optimizer state')
    p.add_argument('checkpoint')
    p.add_argument('out')
    p.set_defaults(func=_export)

    p = sub.add_parser('bench', help='side-by-side benchmarks')
    p.add_argument('what', choices=['latency'])
    p.add_argument('--task', default='fetch_reach')
    p.add_argument('--rounds', type=int, default=2000)
    p.set_defaults(func=_bench)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == '__main__':
    sys.exit(main())
