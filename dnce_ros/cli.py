"""The ``dnce`` command: training, evaluation, the demo and benchmarks, without ROS tooling."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dnce_ros import cli_learner


def _train(args) -> int:
    from training.config import TrainConfig
    from training.trainer import NonFiniteLoss, train
    overrides = {'task': args.task, 'algo': args.algo, 'seed': args.seed,
                 'total_env_steps': args.steps, 'eval_every': args.eval_every,
                 'eval_episodes': args.eval_episodes, 'min_replay': args.min_replay,
                 'num_envs': args.num_envs, 'batch_size': args.batch_size}
    config_path = args.config or _default_config()
    try:
        # --set KEY=VALUE: any other config key, VALUE read as YAML ([32, 32], 1.0, true).
        for item in args.set or []:
            key, sep, value = item.partition('=')
            if not sep or not key:
                raise ValueError(f'--set expects KEY=VALUE, got {item!r}')
            overrides[key.strip()] = _yaml_value(value)
        config = TrainConfig.from_yaml(config_path, **overrides)
    except (ValueError, OSError) as exc:
        print(f'dnce train: {exc}', file=sys.stderr)
        return 2
    if args.bag:
        from dnce_ros.cli_learner import train_from_bags
        return train_from_bags(args, config)
    try:
        summary = train(config, args.out, resume=args.resume, device=args.device,
                        progress=not args.quiet)
    except (KeyError, ValueError, NonFiniteLoss) as exc:
        print(f'dnce train: {exc.args[0] if exc.args else exc}', file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


def _yaml_value(text: str):
    import yaml
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f'--set value {text!r} is not YAML: {exc}') from None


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
    if args.what == 'ingest':
        from dnce_ros.cli_learner import bench_ingest
        return bench_ingest(args)
    if args.what == 'env':
        from sim_bridge.bench_env import run_env_bench
        from sim_bridge.tasks import RenderingUnavailable
        try:
            run_env_bench(args.steps, args.tasks)  # prints the table and the JSON line
        except (KeyError, RenderingUnavailable) as exc:
            print(f'dnce bench env: {exc.args[0]}', file=sys.stderr)
            return 2
        return 0
    if args.what == 'update':
        from training.bench_update import run_update_bench
        print(json.dumps(run_update_bench(seconds=args.update_seconds, rounds=args.bench_rounds,
                                          device=args.device, threads=args.threads)))
        return 0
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
    p.add_argument('--set', action='append', metavar='KEY=VALUE',
                   help='override any config key, e.g. --set hidden=[32,32] '
                   '--set consistency_weight=1.0 (repeatable)')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    cli_learner.add_train_args(p)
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
    p.add_argument('what', choices=['latency', 'update', 'env', 'ingest'],
                   help='latency: observation->action round trip over DDS; update: critic+'
                   'actor updates/s of every algorithm vs literal Alg. 1 and dense matmul '
                   'GFLOP/s; env: env steps/s '
                   'raw vs through the task registry, every task; ingest: transitions/s the '
                   'learner ingests from 1, 2, 4 robots and its updates/s meanwhile')
    p.add_argument('--task', default='fetch_reach', help='latency: the task')
    p.add_argument('--rounds', type=int, default=2000, help='latency: round trips')
    p.add_argument('--steps', type=int, default=600, help='env: steps per task and side')
    p.add_argument('--threads', type=int, default=None, help='update: torch intra-op threads')
    p.add_argument('--update-seconds', type=float, default=1.0,
                   help='update: seconds per entry and round')
    p.add_argument('--bench-rounds', type=int, default=3, help='update: interleaved rounds')
    p.add_argument('--device', default=None, help="update: 'cpu' or 'cuda' (default: auto)")
    p.add_argument('--tasks', nargs='+', default=None, metavar='TASK',
                   help='env: only these tasks (default: all)')
    cli_learner.add_bench_args(p)
    p.set_defaults(func=_bench)
    cli_learner.add_subcommands(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == '__main__':
    sys.exit(main())
