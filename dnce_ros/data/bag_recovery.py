"""
Reading what survives of a damaged bag: MCAP record by record, sqlite3 row by row.

Used when ``rosbags`` cannot read a bag (truncated file, a killed recorder that left no
metadata.yaml, corrupt bytes). Each reader takes a report object whose ``problem(text, n)``
counts what was lost and why (``bag_reader.BagReport``), and returns the raw messages of the
learner's topics as (topic, type, log_time, CDR bytes).
"""
from __future__ import annotations

import mmap
import sqlite3
import struct
import zlib
from pathlib import Path

from dnce_ros.data.bag_topics import TOPIC_TYPES, split_topic

try:  # Python 3.14+
    from compression import zstd
except ImportError:  # pragma: no cover - older Pythons use the backport rosbags depends on
    from backports import zstd


class McapScan:
    """Record-by-record MCAP reading that survives truncation and corrupt bytes."""

    KNOWN_OPS = set(range(0x01, 0x11))

    def __init__(self, path: Path, report):
        self.path, self.report = path, report
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str]] = {}
        self.messages: list[tuple[str, str, int, bytes]] = []

    @staticmethod
    def _string(buf, pos: int) -> tuple[str, int]:
        (n,) = struct.unpack_from('<I', buf, pos)
        if pos + 4 + n > len(buf):
            raise ValueError('string beyond its record')
        return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n

    def run(self) -> None:
        with open(self.path, 'rb') as f:
            try:
                buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except ValueError:
                self.report.problem(f'{self.path.name} is empty')
                return
            try:
                if bytes(buf[:8]) != b'\x89MCAP0\r\n':
                    self.report.problem(f'{self.path.name} is not an MCAP file')
                    return
                self._records(memoryview(buf), 8, len(buf), top=True)
            finally:
                buf.close()

    def _records(self, buf, pos: int, end: int, top: bool, times=None,
                 cut: bool = False) -> None:
        where = 'file' if top else 'chunk'
        while pos < end:
            if pos + 9 > end:
                self.report.problem(f'{where} ends inside a record header (truncated)')
                return
            op = buf[pos]
            (length,) = struct.unpack_from('<Q', buf, pos + 1)
            body, stop = pos + 9, pos + 9 + length
            if op not in self.KNOWN_OPS:
                resync = self._resync(buf, pos + 1, end, top, times)
                self.report.problem(f'corrupt bytes in the {where} (skipped to the next '
                                    f'readable record)')
                if resync is None:
                    return
                pos = resync
                continue
            if stop > end:
                if top and op == 0x06:
                    self._chunk(buf, body, end, truncated=True)
                    self.report.problem('file ends inside a chunk (truncated); messages after '
                                        'the cut are lost')
                elif top:
                    self.report.problem('file ends inside a record (truncated)')
                elif cut:
                    pass  # the end of a chunk that the file cuts: reported once, above
                else:
                    resync = self._resync(buf, pos + 1, end, top, times)
                    self.report.problem('corrupt record length in a chunk (skipped to the next '
                                        'readable record)')
                    if resync is not None:
                        pos = resync
                        continue
                return
            try:
                if op in (0x02, 0x0F) and top:  # footer / data end: the summary follows
                    return
                if op == 0x03:
                    (sid,) = struct.unpack_from('<H', buf, body)
                    name, _ = self._string(buf, body + 2)
                    self.schemas[sid] = name
                elif op == 0x04:
                    cid, sid = struct.unpack_from('<HH', buf, body)
                    topic, _ = self._string(buf, body + 4)
                    self.channels[cid] = (topic, self.schemas.get(sid, ''))
                elif op == 0x05:
                    self._message(buf, body, stop)
                elif op == 0x06 and top:
                    self._chunk(buf, body, stop, truncated=False)
            except (struct.error, ValueError, UnicodeDecodeError):
                self.report.problem(f'unreadable record in the {where}')
            pos = stop

    def _message(self, buf, body: int, stop: int) -> None:
        cid, _seq, log_time = struct.unpack_from('<HIQ', buf, body)
        channel = self.channels.get(cid)
        if channel is None:
            self.report.problem('messages of a channel whose definition is lost')
            return
        topic, msgtype = channel
        if split_topic(topic)[1] in TOPIC_TYPES:
            self.messages.append((topic, msgtype, log_time, bytes(buf[body + 22:stop])))

    def _chunk(self, buf, body: int, stop: int, truncated: bool) -> None:
        try:
            start_t, end_t, size, crc = struct.unpack_from('<QQQI', buf, body)
            compression, pos = self._string(buf, body + 28)
            (length,) = struct.unpack_from('<Q', buf, pos)
        except (struct.error, ValueError, UnicodeDecodeError):
            self.report.problem('unreadable chunk header')
            return
        data = buf[pos + 8:min(pos + 8 + length, stop)]
        complete = len(data) == length
        if compression == '':
            records = data
        elif compression == 'zstd':
            try:
                records = zstd.ZstdDecompressor().decompress(bytes(data))
            except zstd.ZstdError:
                self.report.problem('a zstd chunk that does not decompress (dropped)')
                return
        else:
            self.report.problem(f'a chunk compressed with {compression!r}, which this reader '
                                f'cannot decompress (dropped)')
            return
        if complete and crc and zlib.crc32(records) != crc:
            self.report.problem('a chunk that fails its CRC (dropped)')
            return
        self._records(memoryview(records), 0, len(records), top=False, times=(start_t, end_t),
                      cut=not complete)

    def _resync(self, buf, pos: int, end: int, top: bool, times) -> int | None:
        """Find the next offset that starts a plausible record (a chunk, or a message)."""
        limit = len(buf) if top else end
        while pos + 9 <= limit:
            op = buf[pos]
            if op in (0x05, 0x06):
                (length,) = struct.unpack_from('<Q', buf, pos + 1)
                if 22 <= length <= limit - pos - 9:
                    if op == 0x06 and top:
                        start_t, end_t = struct.unpack_from('<QQ', buf, pos + 9)
                        if start_t <= end_t:
                            return pos
                    elif op == 0x05:
                        cid, _seq, log_time = struct.unpack_from('<HIQ', buf, pos + 9)
                        if cid in self.channels and (times is None
                                                     or times[0] <= log_time <= times[1]):
                            return pos
            pos += 1
        return None


def _padded_copy(path: Path, scratch: Path) -> Path | None:
    """
    Copy a truncated sqlite3 file padded with zero pages to the size its header states.

    SQLite refuses a whole file whose schema points past its end; padded, every page that
    survived can be read again and the lost ones fail on their own.
    """
    with open(path, 'rb') as f:
        header = f.read(100)
    if len(header) < 100 or not header.startswith(b'SQLite format 3\x00'):
        return None
    (page_size,) = struct.unpack('>H', header[16:18])
    page_size = 65536 if page_size == 1 else page_size
    (pages,) = struct.unpack('>I', header[28:32])
    size = path.stat().st_size
    if not pages or pages * page_size <= size:
        return None
    copy = scratch / path.name
    with open(path, 'rb') as src, open(copy, 'wb') as dst:
        while chunk := src.read(1 << 20):
            dst.write(chunk)
        dst.truncate(pages * page_size)
    return copy


def _sqlite_topics(path: Path):
    conn = sqlite3.connect(f'file:{path}?immutable=1', uri=True)
    topics = {tid: (name, msgtype) for tid, name, msgtype in
              conn.execute('SELECT id, name, type FROM topics')}
    return conn, topics


def sqlite_messages(path: Path, report, expected: int | None):
    """Rows of a sqlite3 bag, one range at a time, skipping what the file cannot give."""
    import tempfile
    with tempfile.TemporaryDirectory() as scratch:
        try:
            conn, topics = _sqlite_topics(path)
        except sqlite3.Error as exc:
            copy = _padded_copy(path, Path(scratch))
            if copy is None:
                report.problem(f'{path.name} is not a readable sqlite3 file ({exc})')
                return {}, []
            report.problem(f'{path.name} is shorter than its header says (truncated); read '
                           f'what is left')
            try:
                conn, topics = _sqlite_topics(copy)
            except sqlite3.Error as exc:
                report.problem(f'{path.name}: the topics table is unreadable ({exc})')
                return {}, []
        return _sqlite_rows(conn, topics, report, expected)


def _sqlite_rows(conn, topics, report, expected: int | None):
    wanted = {tid for tid, (name, _) in topics.items() if split_topic(name)[1] in TOPIC_TYPES}
    out = []
    try:
        (last,) = conn.execute('SELECT max(id) FROM messages').fetchone()
    except sqlite3.Error:
        last = expected  # None: unknown, read on until the rows end
    budget = [20_000]  # queries spent isolating bad rows, so a huge bad file stays quick
    good = [0]         # highest id read

    def read(lo: int, hi: int) -> list[tuple[int, int]]:
        """Read rows lo..hi; return the id ranges that failed."""
        try:
            got = conn.execute('SELECT id, topic_id, timestamp, data FROM messages '
                               'WHERE id BETWEEN ? AND ?', (lo, hi)).fetchall()
        except sqlite3.Error:
            budget[0] -= 1
            if lo == hi or budget[0] <= 0:
                return [(lo, hi)]
            mid = (lo + hi) // 2
            return read(lo, mid) + read(mid + 1, hi)
        for row_id, tid, timestamp, data in got:
            good[0] = max(good[0], row_id)
            if tid in wanted:
                name, msgtype = topics[tid]
                out.append((name, msgtype, timestamp, bytes(data)))
        return [] if got or last is not None else [(-1, -1)]  # (-1, -1): past the end

    step, failed, lo, failing_blocks = 512, [], 1, 0
    while last is None or lo <= last:
        bad = read(lo, lo + step - 1 if last is None else min(lo + step - 1, last))
        if bad == [(-1, -1)]:
            break
        failed += bad
        whole = sum(hi - first + 1 for first, hi in bad) == step
        failing_blocks = failing_blocks + 1 if whole else 0
        if last is None and failing_blocks >= 8:
            break  # only unreadable pages for a while: the end of a truncated file
        lo += step
    lost = sum(min(hi, good[0] if last is None else hi) - first + 1 for first, hi in failed
               if last is not None or first <= good[0])
    if lost:
        report.problem('rows the sqlite3 file cannot give (truncated or corrupt pages)', lost)
    if last is None and any(h > good[0] for _, h in failed):
        report.problem(f'unreadable pages after row {good[0]}: how many rows they held is '
                       f'unknown without metadata.yaml')
    out.sort(key=lambda m: m[2])
    conn.close()
    return {name: t for name, t in topics.values()}, out
