"""``dnce export``: copy a checkpoint without its optimiser state."""
from __future__ import annotations

from dnce_ros.cli.common import err


def add_parser(sub) -> None:
    p = sub.add_parser('export', help='copy a checkpoint without optimizer state')
    p.add_argument('checkpoint')
    p.add_argument('out')
    p.set_defaults(func=run)


def run(args) -> int:
    from training.checkpoint import CheckpointError, export_weights
    try:
        export_weights(args.checkpoint, args.out)
    except CheckpointError as exc:
        err('export', str(exc))
        return 2
    print(f'wrote {args.out}')
    return 0
