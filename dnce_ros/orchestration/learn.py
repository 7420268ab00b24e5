"""
``dnce learn``: train from scratch through ROS, with every node a process (launch-free).

Starts ``learner_node`` (it writes an initial, untrained actor), then N robots, each a
``sim_bridge`` (auto_reset, sampling its own training goals) and a ``policy_node`` in training
mode (stochastic actor, hot-swapped as the learner announces new ones) in namespace
``/robot_i``; optionally the bag recorder. The learner evaluates the policy mode every
``eval_every`` env steps exactly as ``dnce train`` does and stops at the budget; progress is
read from its ``status.json`` and ``progress.csv``.
"""
from __future__ import annotations

import contextlib
import csv
import json
import signal
import time
from pathlib import Path

from dnce_ros.orchestration.logs import LOG_BACKUPS, LOG_MAX_BYTES
from dnce_ros.orchestration.processes import ProcessGroup, ros_environment, wait_until


@contextlib.contextmanager
def stop_children_on_sigterm():
    """Turn SIGTERM into SystemExit, so the ProcessGroup stops its children before we go."""
    def handler(signum, frame):
        raise SystemExit(128 + signum)
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_progress(out_dir: Path) -> list[dict]:
    try:
        with open(out_dir / 'progress.csv') as f:
            return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
    except OSError:
        return []


def first_reaching(rows: list[dict], threshold: float) -> dict | None:
    return next((r for r in rows if r['eval_success'] >= threshold), None)


def start_learner(group: ProcessGroup, out_dir: Path, env: dict, log_dir, **params):
    from training.config import coerce, ros_fields
    config_keys = {name for name, _, _ in ros_fields()}
    params = {k: coerce(k, v) if k in config_keys else v
              for k, v in params.items() if v is not None and v != ''}
    return group.start('learner_node', {'out_dir': str(out_dir), 'status_period': 0.5,
                                        **params}, env=env, log_dir=log_dir)


def start_robots(group: ProcessGroup, task: str, robots: int, actor: str, seed: int, env: dict,
                 log_dir, learner_dir: Path | None = None, training: bool = True) -> None:
    """
    Start the sims, then (once the learner sees them) the policy nodes.

    DDS delivers nothing sent before a publisher and a subscriber matched, and nothing moves
    before a policy answers: a sim alone only re-sends its first observation. So with
    ``learner_dir`` we wait until the learner's status shows each sim as a publisher of
    ``observation`` and ``episode_end``; actions a policy sends before the learner has
    discovered it are then counted as joining late (``joined_mid_episode``), never unknown.
    """
    for i in range(robots):
        # Full episodes, as `dnce train` collects them (the paper's fixed-length episodes):
        # ending on success would change what the learner's replay holds.
        group.start('sim_bridge', {'task': task, 'seed': seed * 100_003 + i * 10_007,
                                   'auto_reset': True, 'sample_goals': True,
                                   'end_on_success': False},
                    namespace=f'/robot_{i}', env=env, log_dir=log_dir)
    if learner_dir is not None and robots:
        def matched():
            found = (read_json(Path(learner_dir) / 'status.json') or {}).get('robots', {})
            return all(min(found.get(f'/robot_{i}', {}).get('publishers', {}).get(k, 0)
                           for k in ('observation', 'episode_end')) >= 1
                       for i in range(robots))
        wait_until(matched, 120.0, group=group, what='the learner to discover the sims')
    for i in range(robots):
        group.start('policy_node', {'task': task, 'checkpoint': actor, 'training': training,
                                    'seed': seed * 1000 + i},
                    namespace=f'/robot_{i}', env=env, log_dir=log_dir)


def wait_for_actor(out_dir: Path, group: ProcessGroup, timeout: float = 120.0) -> str:
    wait_until(lambda: (read_json(out_dir / 'status.json') or {}).get('actor'), timeout,
               group=group, what='the learner\'s first actor')
    return read_json(out_dir / 'status.json')['actor']


def run_learning(task: str = 'fetch_reach', robots: int = 4, steps: int = 20_000,
                 out_dir: str | Path = 'runs/learn', config: str = '', seed: int = 0,
                 eval_every: int | None = None, eval_episodes: int | None = None,
                 overrides: dict | None = None, record: str = '', storage: str = 'mcap',
                 log_dir=None, until: float | None = None, timeout: float = 3600.0,
                 progress=None, log_max_bytes: int = LOG_MAX_BYTES,
                 log_backups: int = LOG_BACKUPS) -> dict:
    """
    Run the whole loop until ``steps`` env steps (or eval success >= ``until``).

    Each node's output goes to ``log_dir`` (default ``out_dir/logs``), in files that roll at
    ``log_max_bytes`` with ``log_backups`` older ones kept (``orchestration.logs``).
    """
    out_dir = Path(out_dir).resolve()
    if (out_dir / 'checkpoint.safetensors').exists():
        raise FileExistsError(f'{out_dir} holds a previous run; choose a new --out')
    out_dir.mkdir(parents=True, exist_ok=True)
    log_dir = Path(log_dir) if log_dir else out_dir / 'logs'
    env = ros_environment()
    env.setdefault('OMP_NUM_THREADS', '1')
    started = time.perf_counter()
    with stop_children_on_sigterm(), \
            ProcessGroup(log_max_bytes, log_backups) as group:
        learner = start_learner(
            group, out_dir, env, log_dir, task=task, robots=robots, config=config, seed=seed,
            total_env_steps=steps, exit_when_done=True, resume=False, eval_every=eval_every,
            eval_episodes=eval_episodes, **(overrides or {}))
        actor = wait_for_actor(out_dir, group)
        if record:
            group.start('bag_recorder', {'out': str(Path(record).resolve()),
                                         'storage': storage, 'robots': robots},
                        env=env, log_dir=log_dir)
        start_robots(group, task, robots, actor, seed, env, log_dir, out_dir)
        robots_started = time.perf_counter()
        deadline = started + timeout
        status: dict = {}
        while learner.alive():
            for child in group.children:
                if child is not learner and not child.alive():
                    group.check()
            status = read_json(out_dir / 'status.json') or status
            if progress is not None:
                progress(status)
            rows = read_progress(out_dir)
            if until is not None and first_reaching(rows, until):
                break
            if time.perf_counter() > deadline:
                raise TimeoutError(f'the run took longer than {timeout:.0f} s')
            time.sleep(0.5)
        codes = {}
        for child in reversed(group.children):  # robots and recorder first, the learner last
            codes[child.name] = child.stop(timeout=30.0 if child is learner else 5.0)
    status = read_json(out_dir / 'status.json') or status
    rows = read_progress(out_dir)
    reached = first_reaching(rows, 0.8)
    summary = {
        'task': task, 'robots': robots, 'seed': seed, 'env_steps': status.get('env_steps'),
        'updates': status.get('updates'), 'learner_wall_s': status.get('wall_s'),
        'total_wall_s': round(time.perf_counter() - started, 1),
        'startup_s': round(robots_started - started, 1),
        'final_success': rows[-1]['eval_success'] if rows else None,
        'best_success': max((r['eval_success'] for r in rows), default=None),
        'env_steps_to_0.8': reached['env_steps'] if reached else None,
        'wall_s_to_0.8': reached['wall_s'] if reached else None,
        'lost_transitions': status.get('lost_transitions'),
        'announced_transitions': status.get('announced_transitions'),
        'exit_codes': codes, 'out_dir': str(out_dir),
    }
    (out_dir / 'summary.json').write_text(json.dumps(summary, indent=2))
    return summary
