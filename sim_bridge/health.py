"""
What a node reports on ``/diagnostics``, without ROS: rates, latencies, counts and staleness.

Every node keeps a few ``Meter``s (events per second and, where it times something, the
latency of each event over the last report period) and turns them into one DiagnosticStatus
a second; the levels are decided here so that they mean the same in every node.
"""
from __future__ import annotations

import time

import numpy as np

OK, WARN, ERROR = 0, 1, 2
LEVEL_BYTES = {OK: b'\x00', WARN: b'\x01', ERROR: b'\x02'}


class Meter:
    """Counts events (and optional durations) between two ``report`` calls."""

    def __init__(self):
        self.total = 0
        self.last_at: float | None = None
        self._count = 0
        self._durations: list[float] = []
        self._since = time.monotonic()

    def tick(self, duration: float | None = None) -> None:
        self.total += 1
        self._count += 1
        self.last_at = time.monotonic()
        if duration is not None and len(self._durations) < 100_000:
            self._durations.append(duration)

    def age(self) -> float | None:
        """Seconds since the last event, None before the first."""
        return None if self.last_at is None else time.monotonic() - self.last_at

    def report(self) -> dict:
        """Return rate [1/s] and latency p50/max [us] since the last report, and restart."""
        now = time.monotonic()
        span = max(now - self._since, 1e-9)
        out = {'rate_hz': self._count / span, 'total': self.total}
        if self._durations:
            d = np.asarray(self._durations) * 1e6
            out['latency_p50_us'] = float(np.percentile(d, 50))
            out['latency_max_us'] = float(d.max())
        self._count, self._durations, self._since = 0, [], now
        return out


class Worst:
    """The worst level seen and the messages that raised it, in the order they came."""

    def __init__(self):
        self.level = OK
        self.reasons: list[str] = []

    def raise_to(self, level: int, reason: str) -> None:
        if level > OK:
            self.reasons.append(reason)
        self.level = max(self.level, level)

    def message(self, ok_text: str) -> str:
        return '; '.join(self.reasons) if self.reasons else ok_text
