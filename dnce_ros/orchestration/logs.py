"""
Children's output in files that roll: a node running for days keeps a bounded log.

A child started with a log directory writes its stdout and stderr into a pipe; a thread of the
parent copies it, line by line, into ``<name>.log``. Before a line would take that file past
``max_bytes`` the file rolls, as ``logging.handlers.RotatingFileHandler`` rolls its files:
``<name>.log`` becomes ``<name>.log.1``, ``.1`` becomes ``.2`` and so on, and the one past
``backups`` is deleted. So a child's output takes at most ``(backups + 1) * max_bytes`` on disk
whatever it writes, and the newest lines are always in ``<name>.log``.

The copy never stops the child: when the disk is full or the directory read-only, lines are
dropped (counted in ``dropped_lines``) and the pipe is drained all the same, so a child never
blocks on its own output; writing resumes at the next line that can be written.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path

# Defaults for every child's log: 10 MiB per file and 3 older files, so at most 40 MiB per
# node. A soak writes ~0.1 MB/h in all, so at the defaults nothing rolls in normal use; a node
# logging a problem a second with a 10 kB payload rolls about once a quarter of an hour.
LOG_MAX_BYTES = 10 * 2**20
LOG_BACKUPS = 3
# The longest piece of a line read at once (a line without an end is copied in pieces).
_CHUNK = 64 * 1024


def log_files(path: str | Path, backups: int | None = None) -> list[Path]:
    """Return ``path`` and its rolled files that exist, oldest first."""
    path = Path(path)
    rolled, i = [], 1
    while backups is None or i <= backups:
        older = path.with_name(f'{path.name}.{i}')
        if not older.exists():
            break
        rolled.append(older)
        i += 1
    return rolled[::-1] + ([path] if path.exists() else [])


def read_log(path: str | Path) -> str:
    """Return the text of a log and of its rolled files that are left, oldest first."""
    return ''.join(p.read_text(errors='replace') for p in log_files(path))


class RollingLog:
    """A file of at most ``max_bytes`` that rolls into ``backups`` older ones (see module)."""

    def __init__(self, path: str | Path, max_bytes: int = LOG_MAX_BYTES,
                 backups: int = LOG_BACKUPS):
        if max_bytes < 1 or backups < 0:
            raise ValueError(f'a rolling log needs max_bytes >= 1 and backups >= 0, got '
                             f'{max_bytes} and {backups}')
        self.path, self.max_bytes, self.backups = Path(path), int(max_bytes), int(backups)
        self.rolls = 0
        self.dropped_lines = 0
        self._file = None
        self._size = 0
        self._lock = threading.Lock()
        self._open('wb')  # a new child starts a new log, as the plain file did

    def _open(self, mode: str) -> bool:
        try:
            self._file = open(self.path, mode)
            self._size = self._file.tell() if mode == 'ab' else 0
            return True
        except OSError:
            self._file = None
            return False

    def _roll(self) -> None:
        self._close()
        for i in range(self.backups, 0, -1):
            src = self.path if i == 1 else self.path.with_name(f'{self.path.name}.{i - 1}')
            dst = self.path.with_name(f'{self.path.name}.{i}')
            if src.exists():
                os.replace(src, dst)  # the one past ``backups`` is overwritten: deleted
        self.rolls += 1
        self._open('wb')

    def write(self, data: bytes) -> None:
        """Append ``data`` (a line, or a piece of one), rolling first if it would not fit."""
        if not data:
            return
        if len(data) > self.max_bytes:
            data = data[-self.max_bytes:]  # the end of a line longer than a whole file
        with self._lock:
            try:
                if self._file is None and not self._open('ab'):
                    self.dropped_lines += 1
                    return
                if self._size and self._size + len(data) > self.max_bytes:
                    self._roll()
                    if self._file is None:
                        self.dropped_lines += 1
                        return
                self._file.write(data)
                self._file.flush()  # readers (tests, log_tail) see each line as it comes
                self._size += len(data)
            except OSError:  # full disk, read-only: drop the line, try again with the next
                self.dropped_lines += 1
                self._close()

    def _close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None

    def close(self) -> None:
        with self._lock:
            self._close()


class OutputPump:
    """A daemon thread copying a child's output pipe into a ``RollingLog`` until it closes."""

    def __init__(self, stream, log: RollingLog):
        self.stream, self.log = stream, log
        self.thread = threading.Thread(target=self._run, daemon=True,
                                       name=f'log:{log.path.name}')
        self.thread.start()

    def _run(self) -> None:
        try:
            for piece in iter(lambda: self.stream.readline(_CHUNK), b''):
                self.log.write(piece)
        except (OSError, ValueError):
            pass  # the pipe went away
        finally:
            try:
                self.stream.close()
            except OSError:
                pass
            self.log.close()

    def join(self, timeout: float | None = None) -> None:
        self.thread.join(timeout)
