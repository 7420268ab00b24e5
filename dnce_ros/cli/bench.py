"""``dnce bench WHAT``: side-by-side benchmarks, each ending with one JSON line of figures."""
from __future__ import annotations

import json

from dnce_ros.cli.common import err


def add_parser(sub) -> None:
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
    p.add_argument('--robots', type=int, nargs='+', default=[0, 1, 2, 4],
                   help='ingest: numbers of robots, side by side (0 = updates alone)')
    p.add_argument('--seconds', type=float, default=20.0, help='ingest: measuring window')
    p.add_argument('--config', default='', help='ingest: learner hyper-parameters')
    p.set_defaults(func=run)


def run(args) -> int:
    if args.what == 'ingest':
        from dnce_ros.bench.ingest import print_table, run_ingest_bench
        figures = run_ingest_bench(args.task, args.robots, args.seconds, args.config)
        print_table(figures)
    elif args.what == 'env':
        from dnce_ros.bench.env import run_env_bench
        from sim_bridge.tasks import RenderingUnavailable
        try:
            run_env_bench(args.steps, args.tasks)  # prints the table and the JSON line
        except (KeyError, RenderingUnavailable) as exc:
            err('bench env', exc.args[0])
            return 2
        return 0
    elif args.what == 'update':
        from dnce_ros.bench.update import run_update_bench
        figures = run_update_bench(seconds=args.update_seconds, rounds=args.bench_rounds,
                                   device=args.device, threads=args.threads)
    else:
        from dnce_ros.bench.latency import print_table, run_latency_bench
        figures = run_latency_bench(args.task, args.rounds)
        print_table(figures)
    print(json.dumps(figures))
    return 0
