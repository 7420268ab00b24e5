"""``dnce bench WHAT``: side-by-side benchmarks, each ending with one JSON line of figures."""
from __future__ import annotations

import json

from dnce_ros.cli.common import err


def add_parser(sub) -> None:
    p = sub.add_parser('bench', help='side-by-side benchmarks')
    p.add_argument('what', choices=['latency', 'update', 'env', 'ingest', 'soak',
                                    'forecast', 'flood', 'fuzz'],
                   help='latency: observation->action round trip over DDS; update: critic+'
                   'actor updates/s of every algorithm vs literal Alg. 1 and dense matmul '
                   'GFLOP/s; env: env steps/s '
                   'raw vs through the task registry, every task; ingest: transitions/s the '
                   'learner ingests from 1, 2, 4 robots and its updates/s meanwhile; soak: '
                   'training through ROS for --minutes, RSS/fds/threads/latency sampled; '
                   'forecast: reach forecast calibration, ETA, flagging and cost (--rounds '
                   'round trips with forecasts on and off); flood: --rate goals/s at '
                   'policy_node and sim_bridge for --seconds; fuzz: --messages generated '
                   'messages on every subscribed topic of every node')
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
    p.add_argument('--robots', type=int, nargs='+', default=None,
                   help='ingest: numbers of robots, side by side (0 = updates alone; default '
                   '0 1 2 4); soak: robots (default 2)')
    p.add_argument('--seconds', type=float, default=None,
                   help='ingest: measuring window (default 20); flood: seconds quiet, then '
                   'flooded (default 60)')
    p.add_argument('--rate', type=float, default=1000.0, help='flood: goals per second')
    p.add_argument('--floor', action='store_true',
                   help='flood: the contention floor; the same flood, with policy_node\'s goal '
                   'spared (the ratio the CPUs alone impose)')
    p.add_argument('--messages', type=int, default=10000,
                   help='fuzz: messages per topic and node')
    p.add_argument('--max-len', type=int, default=10**6,
                   help='fuzz: the longest vector (values; images up to 3x this in bytes)')
    p.add_argument('--fuzz-rounds', type=int, default=2,
                   help='fuzz: rounds the messages are sent in, RSS read after each (memory '
                   'that still grows after the first round is not a high-water mark)')
    p.add_argument('--config', default='', help='ingest: learner hyper-parameters')
    p.add_argument('--minutes', type=float, default=30.0, help='soak: minutes to run')
    p.add_argument('--out', default='', help='soak: directory for samples.jsonl, soak.json, '
                   'the run and its logs (default: a new temporary one)')
    p.add_argument('--checkpoint', default='', help='forecast: checkpoint (default: shipped)')
    p.add_argument('--goals', type=int, default=500, help='forecast: held-out goals')
    p.add_argument('--pairs', type=int, default=4000,
                   help='forecast: relabelled pairs for the Eq. 6 calibration')
    p.add_argument('--ros-goals', type=int, default=200,
                   help='forecast: goals sent through sim_bridge and policy_node (0: none)')
    p.set_defaults(func=run)


def run(args) -> int:
    if args.what == 'flood':
        from dnce_ros.bench.flood import print_table, run_flood_bench
        figures = run_flood_bench(args.task, args.seconds or 60.0, args.rate,
                                  policy_flooded=not args.floor)
        print_table(figures)
    elif args.what == 'fuzz':
        from dnce_ros.bench.fuzz import print_table, run_fuzz
        figures = run_fuzz(args.messages, args.max_len, rounds=args.fuzz_rounds)
        print_table(figures)
    elif args.what == 'soak':
        from dnce_ros.bench.soak import print_table, run_soak
        figures = run_soak(args.minutes, (args.robots or [2])[0], args.task, args.out)
        print_table(figures)
    elif args.what == 'forecast':
        from dnce_ros.bench.forecast import print_table, run_forecast_bench
        try:
            figures = run_forecast_bench(args.task, args.checkpoint, args.goals, args.pairs,
                                         args.rounds, ros_goals=args.ros_goals)
        except (KeyError, ValueError) as exc:
            err('bench forecast', exc.args[0])
            return 2
        print_table(figures)
    elif args.what == 'ingest':
        from dnce_ros.bench.ingest import print_table, run_ingest_bench
        figures = run_ingest_bench(args.task, args.robots or [0, 1, 2, 4],
                                   args.seconds or 20.0, args.config)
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
