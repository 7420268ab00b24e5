"""
rosbag2 recording and reading for the learner, with the pure-Python ``rosbags`` library.

Bags are rosbag2 version 9 (what Jazzy's ``ros2 bag info`` / ``ros2 bag play`` read), mcap by
default or sqlite3, with the standard Jazzy type definitions and hashes, and the offered QoS of
each topic. The learner needs, per robot namespace, ``observation`` and ``action``
(sensor_msgs/msg/JointState) and ``episode_end`` (diagnostic_msgs/msg/DiagnosticArray);
``goal`` (geometry_msgs/msg/PoseStamped) is recorded and read when present. A bag without a
needed topic is refused with ``BagError`` naming the missing topics.

Reading never gives up on a damaged bag: when ``rosbags`` cannot read it (truncated file, a
killed recorder that left no metadata.yaml, corrupt bytes), the storage file is scanned record
by record (MCAP) or row by row (sqlite3) and everything readable is used. ``BagReport`` says
how many messages were read and dropped, and why.
"""
from __future__ import annotations

import collections
import dataclasses
import mmap
import sqlite3
import struct
import zlib
from pathlib import Path

import yaml

from dnce_ros.data.episodes import EpisodeAssembler, feed_message
from sim_bridge import wire

try:  # Python 3.14+
    from compression import zstd
except ImportError:  # pragma: no cover - older Pythons use the backport rosbags depends on
    from backports import zstd

# Learner topic -> message type (rosbag2 spelling), from the wire contract.
TOPIC_TYPES = {kind: msgtype for kind, (msgtype, _) in wire.LEARNER_TOPICS.items()}
REQUIRED = wire.LEARNER_REQUIRED
STORAGES = ('mcap', 'sqlite3')


class BagError(Exception):
    """A bag the learner cannot use at all (missing topics, not a bag)."""


def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def join(namespace: str, name: str) -> str:
    namespace = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{namespace}/{name}'


def robot_namespaces(robots: int, prefix: str = 'robot_') -> list[str]:
    """'' for one robot without a namespace (robots=0), else /robot_0 ... /robot_{N-1}."""
    return [''] if robots <= 0 else [f'/{prefix}{i}' for i in range(robots)]


def learner_topics(namespaces) -> list[tuple[str, str, str]]:
    """(topic, kind, type) of every topic the learner reads, for each namespace."""
    return [(join(ns, kind), kind, msgtype) for ns in namespaces
            for kind, msgtype in TOPIC_TYPES.items()]


def split_topic(topic: str) -> tuple[str, str]:
    """'/robot_0/observation' -> ('/robot_0', 'observation'); '/observation' -> ('', ...)."""
    head, _, kind = ('/' + topic.strip('/')).rpartition('/')
    return head, kind


def check_topics(topics: dict[str, str], where: str) -> list[str]:
    """
    Return the robot namespaces of a bag; BagError names what the learner would miss.

    ``topics`` maps topic name to type. Each namespace with any learner topic must have all
    of ``REQUIRED`` with the right types.
    """
    namespaces: dict[str, dict[str, str]] = collections.defaultdict(dict)
    for topic, msgtype in topics.items():
        ns, kind = split_topic(topic)
        if kind in TOPIC_TYPES:
            namespaces[ns][kind] = msgtype
    problems = []
    wrong = [f'{join(ns, k)} is {t}, not {TOPIC_TYPES[k]}' for ns, kinds in namespaces.items()
             for k, t in kinds.items() if t != TOPIC_TYPES[k]]
    usable = {ns for ns, kinds in namespaces.items() if any(k in REQUIRED for k in kinds)}
    missing = [f'{join(ns, k)} ({TOPIC_TYPES[k]})' for ns in sorted(usable or {''})
               for k in REQUIRED if k not in namespaces.get(ns, {})]
    if missing:
        problems.append('missing the topics the learner needs: ' + ', '.join(missing))
    if wrong:
        problems.append('wrong types: ' + ', '.join(wrong))
    if problems:
        raise BagError(f'{where}: ' + '; '.join(problems)
                       + f' (the bag has: {", ".join(sorted(topics)) or "no topics"})')
    return sorted(usable)


# -- writing --------------------------------------------------------------------------------
def rosbags_qos(profile):
    """Convert an rclpy QoSProfile into the rosbags Qos stored in the bag's metadata."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
    history = {HistoryPolicy.KEEP_LAST: QosHistory.KEEP_LAST,
               HistoryPolicy.KEEP_ALL: QosHistory.KEEP_ALL}.get(
        profile.history, QosHistory.SYSTEM_DEFAULT)
    reliability = {ReliabilityPolicy.RELIABLE: QosReliability.RELIABLE,
                   ReliabilityPolicy.BEST_EFFORT: QosReliability.BEST_EFFORT}.get(
        profile.reliability, QosReliability.SYSTEM_DEFAULT)
    durability = {DurabilityPolicy.TRANSIENT_LOCAL: QosDurability.TRANSIENT_LOCAL,
                  DurabilityPolicy.VOLATILE: QosDurability.VOLATILE}.get(
        profile.durability, QosDurability.SYSTEM_DEFAULT)
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=history, depth=profile.depth, reliability=reliability,
               durability=durability, deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


class BagWriter:
    """
    A rosbag2 (version 9) writer for serialized (CDR) messages; ``flush`` makes data durable.

    ``flush`` closes the pending MCAP chunk, or commits the sqlite3 transaction, so that a
    recorder killed later loses only what came after the last flush.
    """

    def __init__(self, path: str | Path, topics, storage: str = 'mcap'):
        from rosbags.rosbag2 import StoragePlugin, Writer
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {", ".join(STORAGES)}, got {storage!r}')
        self.path = Path(path)
        self.storage = storage
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self.writer = Writer(self.path, version=9, storage_plugin=plugin)
        self.writer.open()
        store = typestore()
        self.connections = {}
        for topic, msgtype, qos in topics:
            self.connections[topic] = self.writer.add_connection(
                topic, msgtype, typestore=store,
                offered_qos_profiles=[rosbags_qos(qos)] if qos is not None else [])
        self.counts = collections.Counter()
        self._closed = False

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        self.writer.write(self.connections[topic], int(timestamp_ns), bytes(data))
        self.counts[topic] += 1

    def flush(self) -> None:
        storage = self.writer.storage
        if storage is None:
            return
        if self.storage == 'mcap' and getattr(storage, 'chunk', None) is not None:
            if storage.chunk.bio.tell():
                storage.close_chunk()
            storage.bio.flush()
        elif self.storage == 'sqlite3' and hasattr(storage, 'conn'):
            storage.conn.commit()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.writer.close()


# -- reading --------------------------------------------------------------------------------
@dataclasses.dataclass
class BagReport:
    path: str
    storage: str = ''
    read: int = 0                       # messages of learner topics read and decoded
    expected: int | None = None         # from metadata.yaml, when there is one
    dropped: int = 0                    # expected - read when known, else the ones we saw fail
    reasons: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    recovered: bool = False             # rosbags could not read it; it was scanned instead
    topics: dict = dataclasses.field(default_factory=dict)

    def problem(self, text: str, count: int = 1) -> None:
        self.reasons[text] += count

    def summary(self) -> str:
        head = (f'{self.path}: {self.read} messages read' +
                (f' of {self.expected}' if self.expected is not None else '') +
                f', {self.dropped} dropped')
        if self.reasons:
            head += ' (' + '; '.join(f'{text}: {n}' if n > 1 else text
                                     for text, n in self.reasons.items()) + ')'
        return head

    def to_dict(self) -> dict:
        return {'path': self.path, 'storage': self.storage, 'read': self.read,
                'expected': self.expected, 'dropped': self.dropped,
                'recovered': self.recovered, 'reasons': dict(self.reasons)}


def _metadata(path: Path, report: BagReport) -> dict | None:
    meta = path / 'metadata.yaml'
    if not meta.exists():
        report.problem('no metadata.yaml (the recorder did not close the bag)')
        return None
    try:
        info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
        info['relative_file_paths']
        return info
    except Exception as exc:  # noqa: BLE001 - any bad metadata means: scan the files
        report.problem(f'metadata.yaml unreadable ({type(exc).__name__})')
        return None


def _storage_files(path: Path, info: dict | None) -> list[Path]:
    if path.is_file():
        return [path]
    if info is not None:
        files = [path / Path(p).name for p in info.get('relative_file_paths', [])]
        if files and all(f.exists() for f in files):
            return files
    return sorted(path.glob('*.mcap')) or sorted(path.glob('*.db3'))


def _rosbags_messages(path: Path):
    """All (topic, type, log_time, raw) via rosbags, or an exception if it cannot."""
    from rosbags.rosbag2 import Reader
    out = []
    with Reader(path) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        wanted = [c for c in reader.connections if split_topic(c.topic)[1] in TOPIC_TYPES]
        if wanted:
            for conn, timestamp, raw in reader.messages(connections=wanted):
                out.append((conn.topic, conn.msgtype, timestamp, bytes(raw)))
    return topics, out


class _McapScan:
    """Record-by-record MCAP reading that survives truncation and corrupt bytes."""

    KNOWN_OPS = set(range(0x01, 0x11))

    def __init__(self, path: Path, report: BagReport):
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


def _sqlite_messages(path: Path, report: BagReport, expected: int | None):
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


def _sqlite_rows(conn, topics, report: BagReport, expected: int | None):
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


def read_bag(path: str | Path) -> tuple[list[tuple[str, str, int, object]], BagReport]:
    """
    Decode the learner topics of a bag: [(topic, kind, log_time, message)], and a report.

    Raises BagError for a path that is not a bag or lacks a needed topic.
    """
    path = Path(path)
    report = BagReport(str(path))
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    info = _metadata(path, report) if path.is_dir() else None
    files = _storage_files(path, info)
    if not files:
        raise BagError(f'{path}: no .mcap or .db3 storage file')
    report.storage = 'sqlite3' if files[0].suffix == '.db3' else 'mcap'
    declared = {}
    if info is not None:
        for entry in info.get('topics_with_message_count', []):
            meta = entry['topic_metadata']
            declared[meta['name']] = meta['type']
            if split_topic(meta['name'])[1] in TOPIC_TYPES:
                report.expected = (report.expected or 0) + int(entry['message_count'])
    raw = None
    if info is not None:
        try:
            check_topics(declared, str(path))
            topics, raw = _rosbags_messages(path)
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001 - anything rosbags cannot do, we scan
            report.problem(f'rosbags could not read it ({type(exc).__name__}: '
                           f'{str(exc)[:120]}); scanned record by record')
    if raw is not None and report.expected is not None and len(raw) < report.expected:
        report.problem(f'rosbags gave {len(raw)} of {report.expected} messages; scanned record '
                       f'by record')
        fallback = raw
        raw = None
    else:
        fallback = None
    if raw is None:
        report.recovered = True
        topics, raw = {}, []
        for file in files:
            if file.suffix == '.db3':
                names, got = _sqlite_messages(file, report, report.expected)
                topics.update(names)
            else:
                scan = _McapScan(file, report)
                scan.run()
                topics.update({t: s for t, s in scan.channels.values()})
                got = scan.messages
            raw.extend(got)
        check_topics({**topics, **declared}, str(path))
        if fallback is not None and len(fallback) > len(raw):
            raw = fallback
    store = typestore()
    decoded, failures = [], collections.Counter()
    for topic, msgtype, log_time, data in raw:
        kind = split_topic(topic)[1]
        if msgtype != TOPIC_TYPES[kind]:
            continue
        try:
            decoded.append((topic, kind, log_time, store.deserialize_cdr(data, msgtype)))
        except Exception:  # noqa: BLE001 - a corrupt payload is counted, not fatal
            failures[topic] += 1
    for topic, n in failures.items():
        report.problem(f'messages on {topic} that do not deserialize', n)
    report.read = len(decoded)
    report.topics = dict(collections.Counter(t for t, *_ in decoded))
    if report.expected is not None:
        report.dropped = max(report.expected - report.read, 0)
    else:
        report.dropped = sum(failures.values())
    return decoded, report


def episodes_from_bags(paths, spec, patience: int = 200):
    """
    Read bags and assemble their episodes: (episodes, bag reports, assembler reports).

    Each bag and robot namespace has its own assembler (stamps restart between recordings).
    """
    episodes, reports, assembled = [], [], []
    for path in paths:
        messages, report = read_bag(path)
        reports.append(report)
        assemblers: dict[str, EpisodeAssembler] = {}
        for topic, kind, _, msg in messages:
            ns = split_topic(topic)[0]
            if ns not in assemblers:
                assemblers[ns] = EpisodeAssembler(spec.state_dim, spec.action_dim,
                                                  f'{path}:{ns or "/"}', patience=patience)
            feed_message(assemblers[ns], kind, msg, spec)
        for assembler in assemblers.values():
            assembler.flush()
            episodes.extend(assembler.pop_episodes())
            assembled.append(assembler.report())
    return episodes, reports, assembled


def write_rollout_bag(path, spec, rollouts, storage: str = 'mcap', namespace: str = '',
                      start_ns: int = 0) -> int:
    """
    Write episodes as sim_bridge sends them (no ROS needed): return the message count.

    ``rollouts`` is a list of (states (T+1, S), actions (T, A), goal xyz or None). Stamps are
    sim time: one control step apart, the next episode one step after the terminal state.
    """
    from rosbags.typesys.stores.ros2_jazzy import (builtin_interfaces__msg__Time as Time,
                                                   diagnostic_msgs__msg__DiagnosticArray as DA,
                                                   diagnostic_msgs__msg__DiagnosticStatus as DS,
                                                   diagnostic_msgs__msg__KeyValue as KV,
                                                   geometry_msgs__msg__Point as Point,
                                                   geometry_msgs__msg__Pose as Pose,
                                                   geometry_msgs__msg__PoseStamped as PS,
                                                   geometry_msgs__msg__Quaternion as Quat,
                                                   sensor_msgs__msg__JointState as JS,
                                                   std_msgs__msg__Header as Header)
    import numpy as np

    store = typestore()
    writer = BagWriter(path, [(t, msgtype, wire.LEARNER_TOPICS[kind][1])
                              for t, kind, msgtype in learner_topics([namespace])], storage)
    dt = int(round(spec.control_dt * 1e9))

    def header(k, frame=''):
        return Header(stamp=Time(sec=k // 1_000_000_000, nanosec=k % 1_000_000_000),
                      frame_id=frame)

    def vector(k, labels, values):
        return JS(header=header(k), name=list(labels), position=np.asarray(values, float),
                  velocity=np.zeros(0), effort=np.zeros(0))

    def put(kind, k, msg):
        writer.write(join(namespace, kind), log[0], store.serialize_cdr(msg, TOPIC_TYPES[kind]))
        log[0] += 1000

    log = [start_ns + 1]
    k = start_ns
    for episode, (states, actions, goal) in enumerate(rollouts):
        if goal is not None:
            put('goal', k, PS(header=header(k, 'world'), pose=Pose(
                position=Point(x=float(goal[0]), y=float(goal[1]), z=float(goal[2])),
                orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0))))
        for t in range(len(actions)):
            put('observation', k, vector(k, spec.state_labels, states[t]))
            put('action', k, vector(k, spec.action_labels, actions[t]))
            k += dt
        put('observation', k, vector(k, spec.state_labels, states[-1]))
        values = {'episode': str(episode), 'steps': str(len(actions)), 'success': 'false',
                  'reason': 'time_limit', 'final_distance': '0.0'}
        put('episode_end', k, DA(header=header(k), status=[DS(
            level=1, name='episode', message='time_limit', hardware_id=namespace,
            values=[KV(key=key, value=value) for key, value in values.items()])]))
        k += dt
    writer.close()
    return sum(writer.counts.values())


def random_rollouts(task: str, steps: int, seed: int = 0):
    """Episodes of uniformly random actions in the task's env (for tests and benchmarks)."""
    import numpy as np

    from sim_bridge import tasks
    spec = tasks.get_spec(task)
    env = tasks.make(task)
    rng = np.random.default_rng(seed)
    rollouts, done = [], 0
    while done < steps:
        obs, _ = env.reset(seed=seed + len(rollouts))
        states, actions = [obs[:spec.state_dim]], []
        for _ in range(min(spec.episode_steps, steps - done)):
            actions.append(rng.uniform(-1, 1, spec.action_dim))
            obs, *_ = env.step(actions[-1])
            states.append(obs[:spec.state_dim])
        done += len(actions)
        rollouts.append((np.array(states), np.array(actions), env.goal_position))
    return rollouts
