"""
The ``dnce`` command: work without ROS tooling.

One module per subcommand (train, eval, demo, learn, record, export, bench, experiment,
forecast, baseline, campaign); each imports what it needs only when it runs.
"""
from __future__ import annotations

import argparse
import sys

from dnce_ros.cli import (baseline, bench, campaign, demo, eval, experiment, export, forecast,
                          learn, record, train)

SUBCOMMANDS = (train, eval, demo, learn, record, export, bench, experiment, forecast, baseline,
               campaign)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='dnce', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == '__main__':
    sys.exit(main())
