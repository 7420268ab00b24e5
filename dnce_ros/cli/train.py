"""``dnce train``: train an algorithm on a task without ROS, or from rosbag2 bags (``--bag``)."""
from __future__ import annotations

import json
import time
from pathlib import Path

from dnce_ros.cli.common import err


def add_parser(sub) -> None:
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
    p.add_argument('--bag', nargs='+', default=None, metavar='DIR',
                   help='train from rosbag2 directories (mcap or sqlite3) instead of '
                   'collecting: updates_per_env_step updates per transition beyond min_replay')
    p.add_argument('--updates', type=int, default=None,
                   help='with --bag: this many updates instead')
    p.set_defaults(func=run)


def yaml_value(text: str):
    import yaml
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f'--set value {text!r} is not YAML: {exc}') from None


def run(args) -> int:
    from training.config import TrainConfig, default_config_path
    from training.trainer import NonFiniteLoss, train
    overrides = {'task': args.task, 'algo': args.algo, 'seed': args.seed,
                 'total_env_steps': args.steps, 'eval_every': args.eval_every,
                 'eval_episodes': args.eval_episodes, 'min_replay': args.min_replay,
                 'num_envs': args.num_envs, 'batch_size': args.batch_size}
    config_path = args.config or default_config_path()
    try:
        # --set KEY=VALUE: any other config key, VALUE read as YAML ([32, 32], 1.0, true).
        for item in args.set or []:
            key, sep, value = item.partition('=')
            if not sep or not key:
                raise ValueError(f'--set expects KEY=VALUE, got {item!r}')
            overrides[key.strip()] = yaml_value(value)
        config = TrainConfig.from_yaml(config_path, **overrides)
    except (ValueError, OSError) as exc:
        err('train', str(exc))
        return 2
    if args.bag:
        return train_from_bags(args, config)
    try:
        summary = train(config, args.out, resume=args.resume, device=args.device,
                        progress=not args.quiet)
    except (KeyError, ValueError, NonFiniteLoss) as exc:
        err('train', exc.args[0] if exc.args else str(exc))
        return 1
    print(json.dumps(summary))
    return 0


def train_from_bags(args, config) -> int:
    import sys

    from tqdm import tqdm

    from dnce_ros.data.bags import BagError, episodes_from_bags
    from sim_bridge.tasks import get_spec
    from training.checkpoint import CheckpointError
    from training.learner_core import LearnerCore, NonFiniteLoss
    try:
        spec = get_spec(config.task)
        episodes, reports, assembled = episodes_from_bags(args.bag, spec)
    except (KeyError, BagError) as exc:
        err('train', exc.args[0])
        return 2
    for report in reports:
        print(report.summary(), file=sys.stderr)
    transitions = sum(e.steps for e in episodes)
    if not episodes:
        err('train', f'no complete episode in {", ".join(args.bag)}')
        return 2
    try:
        core = LearnerCore(config, args.out, args.device, resume=args.resume)
    except CheckpointError as exc:
        err('train', str(exc))
        return 2
    for episode in episodes:
        core.add_episode(episode.states, episode.actions)
    total = core.updates + args.updates if args.updates is not None else core.target_updates
    if args.updates is None and core.replay.num_transitions < config.min_replay:
        err('train', f'the bags hold {transitions} transitions, fewer than min_replay='
            f'{config.min_replay}: lower --min-replay or give --updates')
        return 2
    start = time.perf_counter()
    try:
        for _ in tqdm(range(core.updates, total), disable=args.quiet, unit='update',
                      desc=f'{config.algo} {config.task} from bags', mininterval=2.0):
            core.update()
    except NonFiniteLoss as exc:
        err('train', str(exc))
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
