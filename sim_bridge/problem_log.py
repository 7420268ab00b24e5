"""Bad-input reports that neither flood the log nor hide a second, different problem."""
from __future__ import annotations

import collections
import re
import time

# What varies between two reports of one kind of problem: numbers (values, sizes, stamps) and
# quoted strings (frame ids, labels, paths). Squashed, they leave the kind.
_VARYING = re.compile(r"'[^']*'|\"[^\"]*\"|[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|nan|inf",
                      re.IGNORECASE)


def problem_kind(text: str) -> str:
    """Return ``text`` with its numbers and quoted strings squashed: the kind of problem."""
    return _VARYING.sub('#', text)[:200]


class ProblemLog:
    """
    Log each kind of problem at most once per ``period`` seconds; count every one.

    A kind is the message with its numbers and quoted strings squashed (``problem_kind``), so
    a flood of goals that are each out of bounds in their own way is one kind, while a bad
    frame and a NaN stay two. A report after a quiet spell says how many of its kind were not
    logged meanwhile. At most ``max_kinds`` kinds are remembered (the oldest are forgotten),
    so memory stays bounded whatever arrives. A report longer than ``max_chars`` (a 100 kB
    path, a 10 000-character frame id) is cut there, with its length said, before its kind is
    taken, so garbage cannot make each line a new kind nor a line megabytes long.
    """

    def __init__(self, log, period: float = 1.0, max_kinds: int = 256, clock=time.monotonic,
                 max_chars: int = 500):
        self.log, self.period, self.max_kinds, self.clock = log, period, max_kinds, clock
        self.max_chars = max_chars
        # kind -> [time of the last line logged, reports not logged since]
        self._kinds: collections.OrderedDict = collections.OrderedDict()
        self.count = 0
        self.suppressed = 0

    @property
    def last(self) -> dict:
        """Kinds and the time each was last logged."""
        return {kind: state[0] for kind, state in self._kinds.items()}

    def __call__(self, text: str) -> None:
        self.count += 1
        if len(text) > self.max_chars:
            text = f'{text[:self.max_chars]}... [{len(text)} characters]'
        now = self.clock()
        kind = problem_kind(text)
        state = self._kinds.get(kind)
        if state is not None and now - state[0] < self.period:
            state[1] += 1
            self.suppressed += 1
            return
        skipped = state[1] if state is not None else 0
        self._kinds[kind] = [now, 0]
        self._kinds.move_to_end(kind)
        while len(self._kinds) > self.max_kinds:
            self._kinds.popitem(last=False)
        self.log(text + (f' ({skipped} more like this since the last report)' if skipped
                         else ''))
