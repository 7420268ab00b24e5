"""
What policy_node needs to train with a learner, without ROS: actor hot swap and the outlet.

``ActorUpdates`` loads an announced checkpoint in a background thread (never on the control
path) and hands the new actor over between two observations; a file that cannot be loaded is
refused with a warning and the current actor stays. ``ActionOutlet`` wraps the action
publisher: a re-sent observation (same stamp) gets exactly the answer already given, so a
stochastic actor cannot answer one observation twice differently, and, in training mode, answers
are held while the learner asks the robots to pause (its update-to-data rate limit).
"""
from __future__ import annotations

import threading
from typing import Callable

from sim_bridge import wire


class ActorUpdates:
    """Load actors announced by path off the control path; ``swap`` installs the newest."""

    def __init__(self, load: Callable[[str], object], info: Callable[[str], None],
                 warn: Callable[[str], None]):
        self._load, self._info, self._warn = load, info, warn
        self._lock = threading.Lock()
        self._wanted: str | None = None
        self._ready: tuple[object, str] | None = None
        self._wake = threading.Event()
        self._closed = False
        self.current_path = ''
        self.loaded = 0
        self.refused = 0
        self._thread = threading.Thread(target=self._run, name='actor-loader', daemon=True)
        self._thread.start()

    def request(self, path: str) -> None:
        """Ask for the actor at ``path``; only the latest request is loaded."""
        with self._lock:
            self._wanted = path
        self._wake.set()

    def close(self) -> None:
        """Stop the loader thread (lifecycle cleanup); a load in progress is discarded."""
        self._closed = True
        self._wake.set()
        self._thread.join(timeout=10.0)

    def _run(self) -> None:
        while True:
            self._wake.wait()
            if self._closed:
                return
            with self._lock:
                path, self._wanted = self._wanted, None
                self._wake.clear()
            if path is None:
                continue
            try:
                actor = self._load(path)
            except Exception as exc:  # noqa: BLE001 - any unreadable file is refused alike
                self.refused += 1
                self._warn(f'policy update {path!r} refused, keeping the current actor: {exc}')
                continue
            with self._lock:
                self._ready = (actor, path)

    def swap(self, policy) -> bool:
        """Install a loaded actor into ``policy`` (call between observations)."""
        if self._ready is None:
            return False
        with self._lock:
            ready, self._ready = self._ready, None
        policy.actor, self.current_path = ready
        self.loaded += 1
        self._info(f'actor updated from {self.current_path}')
        return True

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Return True once nothing is waiting to be loaded (for tests)."""
        done = threading.Event()

        def check():
            return self._wanted is None and not self._wake.is_set()
        for _ in range(int(timeout * 100)):
            if check():
                return True
            done.wait(0.01)
        return check()


class ActionOutlet:
    """The action publisher: one answer per observation stamp; held while paused."""

    def __init__(self, publisher, gated: bool = False):
        self.publisher, self.gated = publisher, gated
        self.open = True
        self.held = None
        self.repeats = 0
        self._last_key: int | None = None
        self._last_msg = None

    def resend(self, key: int) -> bool:
        """Send the answer already given to stamp ``key`` again; False when ``key`` is new."""
        if key != self._last_key:
            return False
        self.publish(self._last_msg)
        return True

    def publish(self, msg) -> None:
        key = wire.stamp_key(msg.header.stamp)
        if key == self._last_key:
            msg = self._last_msg  # a re-sent observation: the answer already given
            self.repeats += 1
        else:
            self._last_key, self._last_msg = key, msg
        if self.gated and not self.open:
            self.held = msg
            return
        self.publisher.publish(msg)

    def set_open(self, open_: bool) -> None:
        self.open = bool(open_)
        if self.open and self.held is not None:
            held, self.held = self.held, None
            self.publisher.publish(held)
