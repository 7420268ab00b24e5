"""What every ``dnce`` subcommand shares: one way to report an error."""
from __future__ import annotations

import sys


def err(command: str, text: str) -> None:
    print(f'dnce {command}: {text}', file=sys.stderr)
