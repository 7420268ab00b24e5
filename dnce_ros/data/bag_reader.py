"""
rosbag2 reading for the learner, with the pure-Python ``rosbags`` library.

Reading never gives up on a damaged bag: when ``rosbags`` cannot read it (truncated file, a
killed recorder that left no metadata.yaml, corrupt bytes), the storage file is scanned record
by record (MCAP) or row by row (sqlite3, see ``bag_recovery``) and everything readable is used.
``BagReport`` says how many messages were read and dropped, and why.
"""
from __future__ import annotations

import collections
import dataclasses
from pathlib import Path

import yaml

from dnce_ros.data.bag_recovery import McapScan, sqlite_messages
from dnce_ros.data.bag_topics import BagError, TOPIC_TYPES, check_topics, split_topic, typestore
from dnce_ros.data.episodes import EpisodeAssembler, feed_message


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
                names, got = sqlite_messages(file, report, report.expected)
                topics.update(names)
            else:
                scan = McapScan(file, report)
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
