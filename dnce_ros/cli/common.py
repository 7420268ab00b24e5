"""What every ``dnce`` subcommand shares: one way to report an error, the log options."""
from __future__ import annotations

import sys


def err(command: str, text: str) -> None:
    print(f'dnce {command}: {text}', file=sys.stderr)


def add_log_options(p) -> None:
    """``--log-max-mb`` and ``--log-backups``: the bounds of each node's rolling log file."""
    from dnce_ros.orchestration.logs import LOG_BACKUPS, LOG_MAX_BYTES

    def positive(text):
        value = float(text)
        if not value > 0:
            raise ValueError(text)
        return value

    def count(text):
        value = int(text)
        if value < 0:
            raise ValueError(text)
        return value
    positive.__name__, count.__name__ = 'positive number', 'non-negative integer'
    p.add_argument('--log-max-mb', type=positive, default=LOG_MAX_BYTES / 2**20, metavar='MB',
                   help="each node's log file rolls at this size (default %(default)g MiB)")
    p.add_argument('--log-backups', type=count, default=LOG_BACKUPS, metavar='N',
                   help='rolled log files kept per node, the oldest deleted (default '
                   '%(default)s): at most (N + 1) x MB per node on disk')


def log_bounds(args) -> dict:
    """Return ``add_log_options``' values as the ``log_max_bytes``, ``log_backups`` keywords."""
    return {'log_max_bytes': max(1, int(args.log_max_mb * 2**20)),
            'log_backups': args.log_backups}
