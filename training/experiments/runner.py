"""
Running a grid: train (or resume, or skip) each run, measure it, aggregate the cells.

A run with ``summary.json`` is finished; one with a checkpoint but no summary was killed and
resumes from its checkpoint; measures are recomputed only when missing. With ``ray`` every
(cell, seed batch) is one Ray task that writes the same directories.
"""
from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import socket
import time
from pathlib import Path
from typing import Callable

from sim_bridge import atomic
from training.experiments import paths
from training.experiments.grid import Cell, Experiment, run_config
from training.experiments.measures import MEASURES
from training.experiments.figures import FIGURES
from training.experiments.stats import EPISODES_OF_MEASURE, cell_stats
from training.experiments.verdicts import Side, compare, compare_value

CSV_COLUMNS = ('experiment', 'task', 'variant', 'algo', 'metric', 'mean', 'ci95_low',
               'ci95_high', 'ci95_half', 'seeds', 'seeds_expected', 'complete')


def grid_record(exp: Experiment, seeds: list[int], steps: int) -> dict:
    """Return what grid.json holds: everything that makes two grids the same."""
    return {'experiment': exp.name, 'steps': int(steps), 'seeds': list(seeds),
            'cells': [{'task': c.task, 'algo': c.algo, 'variant': dict(c.variant),
                       'overrides': {k: list(v) if isinstance(v, tuple) else v
                                     for k, v in c.overrides}} for c in exp.cells]}


def grid_difference(old: dict, new: dict) -> str:
    """Say how two grid records differ ('' when they are the same)."""
    problems = []
    for key in ('experiment', 'steps', 'seeds'):
        if old.get(key) != new.get(key):
            problems.append(f'{key}: {old.get(key)!r} in the directory, {new.get(key)!r} now')
    was = {json.dumps(c, sort_keys=True) for c in old.get('cells', [])}
    now = {json.dumps(c, sort_keys=True) for c in new.get('cells', [])}
    if was != now:   # the order of the cells does not make another grid
        gone, added = sorted(was - now), sorted(now - was)
        problems.append('cells differ' + (f'; only in the directory: {gone[:2]}' if gone else '')
                        + (f'; only now: {added[:2]}' if added else ''))
    return '; '.join(problems)


class GridMismatch(ValueError):
    """--resume on a directory made by another grid or config."""


def prepare(exp: Experiment, root: Path, seeds: list[int], steps: int, resume: bool) -> Path:
    """Create (or, with ``resume``, check) ROOT/<name>/grid.json; return ROOT/<name>."""
    out = paths.experiment_dir(root, exp.name)
    record = grid_record(exp, seeds, steps)
    grid_file = paths.grid_file(root, exp.name)
    if grid_file.exists():
        old = json.loads(grid_file.read_text())
        difference = grid_difference(old, record)
        if not resume:
            raise GridMismatch(f'{out} already holds a grid of {old.get("experiment")!r}; pass '
                               f'--resume to continue it, or choose another --out')
        if difference:
            raise GridMismatch(f'--resume refused: {out} was made by another grid or config '
                               f'({difference})')
    elif resume and out.exists() and any(out.iterdir()):
        raise GridMismatch(f'--resume refused: {out} has no grid.json, it was not made by '
                           f'`dnce experiment {exp.name}`')
    out.mkdir(parents=True, exist_ok=True)
    grid_file.write_text(json.dumps(record, indent=1))
    return out


class NotTrained(RuntimeError):
    """With ``train=False``: the run has not finished training."""


def batches(cell: Cell, seeds: list[int]) -> bool:
    """Whether ``cell``'s seeds train side by side (``training.engine``)."""
    from sim_bridge import tasks
    from training import engine_checks
    config = run_config(cell, seeds[0], 1)
    return engine_checks.unsupported_reason(config, tasks.get_spec(config.task)) is None


def _segment(directory: Path) -> int:
    """Env steps of a run's last checkpoint (0: none): runs batched together share it."""
    from training import checkpoint
    path = directory / 'checkpoint.safetensors'
    if not path.exists():
        return 0
    return int(checkpoint.read_numpy(path)[1].get('counters', {}).get('env_steps', 0))


def train_cell(root: Path, cell: Cell, seeds: list[int], steps: int,
               device: str | None = None) -> None:
    """
    Train (or resume) the unfinished runs of ``cell`` for ``seeds``.

    Runs resumed from the same segment train in one process with batched updates, each into
    its own directory exactly as alone; a run another process holds raises RunBusy.
    """
    from training.trainer import train_runs
    groups: dict[int, list[int]] = {}
    for seed in seeds:
        directory = paths.run_dir(root, cell, seed, steps)
        if not (directory / 'summary.json').exists():
            groups.setdefault(_segment(directory), []).append(seed)
    for segment, group in groups.items():
        with contextlib.ExitStack() as locks:
            dirs, configs = [], []
            for seed in group:
                directory = paths.run_dir(root, cell, seed, steps)
                directory.mkdir(parents=True, exist_ok=True)
                locks.enter_context(_run_lock(directory))
                if (directory / 'summary.json').exists():
                    continue  # finished by another process meanwhile
                config = run_config(cell, seed, steps)
                (directory / 'config.json').write_text(json.dumps(config.to_dict(), indent=1))
                dirs.append(directory)
                configs.append(config)
            if configs:
                train_runs(configs, dirs, resume=segment > 0, device=device, progress=False)


def run_one(root: str, exp_name: str, measure: str, cell: Cell, seed: int, steps: int,
            device: str | None = None, train_missing: bool = True,
            batch_seeds: tuple[int, ...] = ()) -> dict:
    """
    Train (or resume, or skip) one run, then measure it; returns the measures.

    ``batch_seeds``: other seeds of the cell to train with this one when the algorithm
    batches. Takes the measure's name rather than looking the experiment up, so a Ray worker
    needs nothing but these arguments.
    """
    directory = paths.run_dir(Path(root), cell, seed, steps)
    config = run_config(cell, seed, steps)
    started = time.perf_counter()
    if not (directory / 'summary.json').exists():
        if not train_missing:
            raise NotTrained(str(directory))
        together = [seed] + [s for s in batch_seeds if s != seed]
        train_cell(Path(root), cell, together if batches(cell, together) else [seed], steps,
                   device)
    measure_file = paths.measure_file(Path(root), exp_name, directory)
    if measure_file.exists():
        return json.loads(measure_file.read_text())
    summary = json.loads((directory / 'summary.json').read_text())
    values = MEASURES[measure](directory, cell, config,
                               paths.experiment_dir(root, exp_name))
    record = {'task': cell.task, 'variant': cell.variant_label, 'algo': cell.algo,
              'seed': seed, 'run': str(directory), 'env_steps': summary['env_steps'],
              'train_wall_s': summary['wall_s'],
              'measure_wall_s': round(time.perf_counter() - started, 1), **values}
    measure_file.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(measure_file, json.dumps(record, indent=1))
    return record


class RunBusy(RuntimeError):
    """Another live process is training this run (two grids share a cell)."""


@contextlib.contextmanager
def _run_lock(directory: Path):
    # Runs are shared between experiments; two processes must not train one run at once.
    lock = directory / 'train.lock'
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            try:
                pid = int(lock.read_text() or 0)
                os.kill(pid, 0)
            except (ValueError, ProcessLookupError, FileNotFoundError):
                lock.unlink(missing_ok=True)   # left by a killed process
                continue
            except PermissionError:
                pass
            raise RunBusy(f'{directory} is being trained by process {pid}') from None
    else:
        raise RunBusy(f'could not lock {directory}')
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        yield
    finally:
        lock.unlink(missing_ok=True)


def _run_batch(root: str, exp_name: str, measure: str, cell: Cell, seeds: list[int],
               steps: int, device: str | None) -> list[dict]:
    # One cell's seeds: batched where the algorithm allows, else one after another.
    return [run_one(root, exp_name, measure, cell, seed, steps, device,
                    batch_seeds=tuple(seeds)) for seed in seeds]


def check_ray_address(address: str, timeout: float = 3.0) -> None:
    """Refuse an unreachable ``host:port`` quickly, before Ray is started or contacted."""
    if address in ('', 'local'):
        return
    target = address.split('://', 1)[-1]
    host, _, port = target.rpartition(':')
    if not host or not port.isdigit():
        raise ConnectionError(f'Ray address {address!r} is not of the form host:port')
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(f'cannot reach Ray at {address}: {exc.strerror or exc}') from None


def run_grid(exp: Experiment, root: str | Path, seeds: list[int] | None = None,
             steps: int | None = None, resume: bool = False, ray_address: str | None = None,
             ray_init_kwargs: dict | None = None, device: str | None = None,
             progress: bool = True, on_run: Callable[[dict], None] | None = None,
             train_missing: bool = True) -> dict:
    """
    Run every (cell, seed) of ``exp`` not yet done, then aggregate; returns the aggregate.

    ``ray_address``: None runs here, one run after another; '' or 'local' starts a local
    Ray; otherwise ``host:port`` of a running cluster (checked first: an unreachable address
    raises ConnectionError and starts nothing). ``train_missing=False`` only measures the
    runs that have finished training (e.g. another grid's shared runs) and leaves the rest out
    of the aggregate, which then shows them as missing seeds.
    """
    seeds = list(range(exp.seeds)) if seeds is None else [int(s) for s in seeds]
    steps = exp.steps if steps is None else int(steps)
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f'seeds must be distinct integers >= 0, got {seeds}')
    if steps < 1:
        raise ValueError(f'steps must be >= 1, got {steps}')
    if ray_address not in (None, '', 'local'):
        check_ray_address(ray_address)
    for cell in exp.cells:   # refuse a bad config before anything runs
        run_config(cell, seeds[0], steps)
    root = Path(root)
    prepare(exp, root, seeds, steps, resume)
    from tqdm import tqdm
    total = len(exp.cells) * len(seeds)
    bar = tqdm(total=total, desc=exp.name, unit='run', disable=not progress)
    if ray_address is None:
        # Seed-major order: a grid stopped early still has every cell, with fewer seeds.
        queue = [(cell, seed) for seed in seeds for cell in exp.cells]
        while queue:
            busy = []
            for cell, seed in queue:
                bar.set_postfix_str(f'{cell.task} {cell.variant_label} {cell.algo} seed {seed}')
                try:
                    record = run_one(str(root), exp.name, exp.measure, cell, seed, steps,
                                     device, train_missing, batch_seeds=tuple(seeds))
                except NotTrained:
                    bar.update(1)
                    continue
                except RunBusy:
                    busy.append((cell, seed))   # another grid trains it: come back later
                    continue
                bar.update(1)
                if on_run:
                    on_run(record)
            if busy and len(busy) == len(queue):
                time.sleep(10)
            queue = busy
    else:
        import ray
        kwargs = dict(ray_init_kwargs or {})
        if ray_address not in ('', 'local'):
            kwargs['address'] = ray_address
        started_here = not ray.is_initialized()
        if started_here:
            ray.init(**kwargs)
        try:
            remote = ray.remote(num_cpus=1)(_run_batch)
            pending = [remote.remote(str(root.resolve()), exp.name, exp.measure, cell, seeds,
                                     steps, device)
                       for cell in exp.cells]
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for record in ray.get(done[0]):
                    bar.update(1)
                    if on_run:
                        on_run(record)
        finally:
            if started_here:
                ray.shutdown()
    bar.close()
    return aggregate(exp, root, seeds, steps)


# -- aggregation -----------------------------------------------------------------------------
def _records(exp: Experiment, root: Path, seeds: list[int], steps: int) -> dict:
    out = {}
    for cell in exp.cells:
        rows = []
        for seed in seeds:
            path = paths.measure_file(root, exp.name, paths.run_dir(root, cell, seed, steps))
            if path.exists():
                rows.append(json.loads(path.read_text()))
        out[cell] = rows
    return out


SKIP_KEYS = {'task', 'variant', 'algo', 'seed', 'run', 'arrays'}


def aggregate(exp: Experiment, root: str | Path, seeds: list[int] | None = None,
              steps: int | None = None) -> dict:
    """
    Write ROOT/<name>/results.csv (+ figures) from whatever runs have been measured.

    A cell with fewer seeds than asked is written with its seed count and complete = 0, and
    the return value says so; it is never reported as if complete.
    """
    root = Path(root)
    grid = json.loads(paths.grid_file(root, exp.name).read_text())
    seeds = grid['seeds'] if seeds is None else seeds
    steps = grid['steps'] if steps is None else steps
    records = _records(exp, root, seeds, steps)
    rows = []
    for cell, runs in records.items():
        metrics = sorted({k for r in runs for k, v in r.items()
                          if k not in SKIP_KEYS and isinstance(v, (int, float))})
        for metric in metrics:
            stats = cell_stats(runs, metric, exp.measure)
            rows.append({'experiment': exp.name, 'task': cell.task,
                         'variant': cell.variant_label, 'algo': cell.algo, 'metric': metric,
                         'mean': stats['mean'], 'ci95_low': stats['low'],
                         'ci95_high': stats['high'], 'ci95_half': stats['half'],
                         'seeds': len(runs), 'seeds_expected': len(seeds),
                         'complete': int(len(runs) == len(seeds))})
    out = paths.experiment_dir(root, exp.name)
    _write_csv(out / 'results.csv', CSV_COLUMNS, rows)
    incomplete = [(c.task, c.variant_label, c.algo, len(r)) for c, r in records.items()
                  if len(r) < len(seeds)]
    floors = _floor_rows(exp, root, records)
    if floors:
        _write_csv(out / 'floors.csv', FLOOR_COLUMNS, floors)
    verdicts = _verdicts(exp, records, floors) + _value_verdicts(exp, records)
    if verdicts:
        _write_csv(out / 'verdicts.csv', VERDICT_COLUMNS, verdicts)
    figures = []
    try:
        figures = FIGURES[exp.measure](exp, out, records, root, steps)
    except Exception as exc:  # a figure must not lose the table  # noqa: BLE001
        figures = [f'figure failed: {exc!r}']
    return {'experiment': exp.name, 'results': str(out / 'results.csv'), 'rows': rows,
            'incomplete': incomplete, 'figures': figures, 'seeds_expected': len(seeds),
            'floors': floors, 'verdicts': verdicts}


FLOOR_COLUMNS = ('task', 'actor', 'success', 'wilson_low', 'wilson_high', 'episodes',
                 'final_distance')
VERDICT_COLUMNS = ('claim', 'task', 'variant', 'a', 'b', 'relation', 'verdict', 'difference',
                   'ci95_low', 'ci95_high', 'p_permutation', 'success_a', 'success_b',
                   'seeds_a', 'seeds_b', 'levelled_a', 'levelled_b', 'floor')


def _write_csv(path: Path, columns, rows) -> None:
    with open(path, 'w', newline='') as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction='ignore')
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f'{v:.6g}' if isinstance(v, float) else v)
                             for k, v in row.items()})


def _floor_rows(exp: Experiment, root: Path, records: dict) -> list[dict]:
    """Return the random and do-nothing actors of each task whose runs measure success."""
    if not any('success' in r for runs in records.values() for r in runs):
        return []
    from sim_bridge import tasks
    from training.experiments.measures import floors
    from training.experiments.verdicts import wilson
    cache = paths.experiment_dir(root, exp.name) / 'floors.json'
    known = json.loads(cache.read_text()) if cache.exists() else {}
    rows = []
    # Per task variant: a floor depends on the variant's arguments (toy_trap's p).
    for task in dict.fromkeys(tasks.variant_name(c.task, c.variant) for c in records):
        if task not in known:
            known[task] = floors(task)
            atomic.write_text(cache, json.dumps(known, indent=1))
        for actor, result in known[task].items():
            episodes = int(result.get('episodes', EPISODES_OF_MEASURE['success']))
            low, high = wilson(int(round(result['success'] * episodes)), episodes)
            rows.append({'task': task, 'actor': actor, 'success': result['success'],
                         'wilson_low': low, 'wilson_high': high, 'episodes': episodes,
                         'final_distance': result['final_distance']})
    return rows


def _side(runs, key: str = 'success') -> Side:
    """Return the seeds' values of ``key`` (success, or a Fig. 8 measure) as a Side."""
    kept = [r for r in runs if r.get(key) is not None]
    last = (tuple(tuple(r.get('arrays', {}).get('last_evals', ())) for r in kept)
            if key == 'success' and all('last_evals' in r.get('arrays', {}) for r in kept)
            else ())
    return Side(tuple(float(r[key]) for r in kept),
                tuple(int(r.get('episodes', EPISODES_OF_MEASURE['success'])) for r in kept), last)


def _value_verdicts(exp: Experiment, records: dict) -> list[dict]:
    """Each ValueClaim of ``exp`` judged in every cell of its algorithm."""
    rows = []
    for claim in exp.value_claims:
        for cell, runs in records.items():
            if cell.algo != claim.algo:
                continue
            exact = [r[claim.exact] for r in runs if claim.exact in r]
            result = compare_value(claim, [r.get(claim.measure) for r in runs],
                                   sum(exact) / len(exact) if exact else None)
            ci = result.get('difference_ci', (math.nan,) * 2)
            rows.append({**result, 'task': cell.task, 'variant': cell.variant_label,
                         'ci95_low': ci[0], 'ci95_high': ci[1]})
    return rows


def _verdicts(exp: Experiment, records: dict, floors: list[dict]) -> list[dict]:
    """Each claim of ``exp`` judged by the verdict rule in every panel that has its sides."""
    from sim_bridge import tasks
    rows = []
    panels = dict.fromkeys((c.task, c.variant) for c in records)
    for task, variant in panels:
        cells = {c.algo: runs for c, runs in records.items()
                 if (c.task, c.variant) == (task, variant)}
        name = tasks.variant_name(task, variant)
        random = next((f for f in floors if f['task'] == name and f['actor'] == 'random_actor'),
                      None)
        floor = random['success'] if random else 0.0
        for claim in exp.claims:
            if not claim.applies_to(task) or (claim.a not in cells and claim.b not in cells):
                continue
            a = _side(cells.get(claim.a, []), claim.measure)
            if claim.b == 'random_actor' and random is not None:
                b = Side((floor,), (int(random['episodes']),), ((floor,) * 3,))
            else:
                b = _side(cells.get(claim.b, []), claim.measure)
            result = compare(claim, a, b, floor)
            rows.append({**result, 'task': task,
                         'variant': ','.join(f'{k}={v}' for k, v in variant) or '-',
                         'ci95_low': result.get('difference_ci', (math.nan,) * 2)[0],
                         'ci95_high': result.get('difference_ci', (math.nan,) * 2)[1]})
    return rows


def summary_table(result: dict, metrics: tuple[str, ...] | None = None) -> str:
    """Format results.csv rows as a plain-text table: mean [95 % CI] (seeds)."""
    lines = []
    for row in result['rows']:
        if metrics and row['metric'] not in metrics:
            continue
        ci = ('' if not math.isfinite(row['ci95_half'])
              else f' [{row["ci95_low"]:.3g}, {row["ci95_high"]:.3g}]')
        seeds = f'{row["seeds"]}/{row["seeds_expected"]} seeds'
        lines.append(f'{row["task"]:<20} {row["variant"]:<8} {row["algo"]:<20} '
                     f'{row["metric"]:<22} {row["mean"]:.4g}{ci} ({seeds})')
    return '\n'.join(lines)
