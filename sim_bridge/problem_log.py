"""Bad-input reports that neither flood the log nor hide a second, different problem."""
import time


class ProblemLog:
    """Log each distinct message at most once per ``period`` seconds; count every one."""

    def __init__(self, log, period: float = 1.0):
        self.log, self.period = log, period
        self.last: dict[str, float] = {}
        self.count = 0

    def __call__(self, text: str) -> None:
        self.count += 1
        now = time.monotonic()
        if now - self.last.get(text, -self.period) >= self.period:
            self.last[text] = now
            self.log(text)
