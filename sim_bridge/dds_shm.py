"""
Fast DDS shared-memory ports that no live process owns, removed before a domain is used.

A Fast DDS reader on the same host listens on a shared-memory port, ``/dev/shm/fastrtps_port<N>``
(N = 7400 + 250 · domain + 11 + 2 · participant index), with its mutex
``sem.fastrtps_port<N>_mutex`` and the lock file ``fastrtps_port<N>_el`` that the owner holds
(flock) for as long as it lives. A SIGKILLed node leaves all three behind, unlocked (and its
mutex possibly taken); a node that closes normally leaves the port and its mutex. A later
participant given the same port number reopens or replaces what it finds, and Fast DDS 2.14
is known to stop delivering between participants after that: a port mutex left held by a
killed process (eProsima/Fast-DDS #1144, whose advice is to clear /dev/shm), or a replaced
port that live writers still hold open (#5053, #5469; PR #4728's fix is not in 2.14). Seen
here: one run in five of the DDS tests, after earlier runs had SIGKILLed nodes on the same
domains, had a policy_node and a learner that never exchanged a message.

Removing the stale ports of a domain before any participant of it starts means every
participant of the domain makes its ports afresh, and nobody holds an old one open. A port
whose lock is held belongs to a live reader and is never touched. Participant data segments
(``fastrtps_<16 hex>`` with ``_el``) left by killed processes only fill /dev/shm (#2790);
they are removed by the same lock rule, domain or not.
"""
from __future__ import annotations

import fcntl
import os
import re
from pathlib import Path

SHM_DIR = Path('/dev/shm')
PORT_BASE, DOMAIN_GAIN = 7400, 250
_PORT = re.compile(r'^fastrtps_port(\d+)$')
_SEGMENT_LOCK = re.compile(r'^fastrtps_[0-9a-f]{16}_(el|sl)$')
_LOCK_SUFFIXES = ('_el', '_sl')


def _locked(path: Path) -> bool:
    """Return whether a live process holds the flock on ``path`` (an absent file is not)."""
    try:
        fd = os.open(path, os.O_RDONLY)  # never O_CREAT: an absent lock stays absent
    except FileNotFoundError:
        return False
    except OSError:
        return True  # unreadable: someone else's, leave it
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def _remove(paths) -> list[str]:
    removed = []
    for path in paths:
        try:
            path.unlink()
            removed.append(path.name)
        except OSError:
            pass  # gone already, or another user's file: theirs to clean
    return removed


def port_domain(port: int) -> int | None:
    """Return the domain id a Fast DDS unicast port number belongs to (None below the base)."""
    return None if port < PORT_BASE else (port - PORT_BASE) // DOMAIN_GAIN


def remove_stale_ports(domain_id: int, shm_dir: Path = SHM_DIR) -> list[str]:
    """
    Remove the shared-memory ports of ``domain_id`` that no live process owns.

    Call before the first participant of the domain starts. Returns the names removed.
    """
    try:
        names = os.listdir(shm_dir)
    except FileNotFoundError:
        return []  # not Linux, or no shared memory: nothing Fast DDS left here
    removed = []
    for name in names:
        match = _PORT.match(name)
        if not match or port_domain(int(match.group(1))) != domain_id:
            continue
        locks = [shm_dir / (name + suffix) for suffix in _LOCK_SUFFIXES]
        if any(_locked(lock) for lock in locks):
            continue
        removed += _remove([shm_dir / name, *locks, shm_dir / f'sem.{name}_mutex'])
    for name in names:
        if _SEGMENT_LOCK.match(name) and not _locked(shm_dir / name):
            removed += _remove([shm_dir / name, shm_dir / name[:-3]])
    return removed
