"""
rosbag2 writing for the learner's topics, with the pure-Python ``rosbags`` library.

Bags are rosbag2 version 9 (what Jazzy's ``ros2 bag info`` / ``ros2 bag play`` read), mcap by
default or sqlite3, with the standard Jazzy type definitions and hashes, and the offered QoS of
each topic.
"""
from __future__ import annotations

import collections
from pathlib import Path

from dnce_ros.data.bag_topics import STORAGES, typestore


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
