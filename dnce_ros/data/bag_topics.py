"""
The learner's bag topics: names per robot namespace, types, and the check that a bag has them.

The learner needs, per robot namespace, ``observation`` and ``action``
(sensor_msgs/msg/JointState) and ``episode_end`` (diagnostic_msgs/msg/DiagnosticArray);
``goal`` (geometry_msgs/msg/PoseStamped) is recorded and read when present. The table itself
is the wire contract's (``sim_bridge.wire.LEARNER_TOPICS``); a bag without a needed topic is
refused with ``BagError`` naming the missing topics.
"""
from __future__ import annotations

import collections

from sim_bridge import wire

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
