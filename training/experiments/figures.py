"""
The figures of each experiment in the paper's form, from the aggregated measures (FIGURES).

Each takes (experiment, its directory, {cell: [run measures]}, ROOT, steps) and returns the
paths it wrote.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from training import calibration
from training.experiments import paths
from training.experiments.grid import REDUCED, TOY, run_config
from training.experiments.measures import OPTIMISATION_KEYS, read_progress
from training.experiments.stats import cell_stats, mean_ci


def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    return plt


def _cell_stats(runs, metric, measure='success'):
    return cell_stats(runs, metric, measure)


def _errors(stats) -> list[list[float]]:
    """Asymmetric error bars from each interval (a Wilson interval stays inside [0, 1])."""
    below = [s['mean'] - s['low'] if math.isfinite(s['low']) else 0.0 for s in stats]
    above = [s['high'] - s['mean'] if math.isfinite(s['high']) else 0.0 for s in stats]
    return [below, above]


def _bars(ax, labels, stats, color=None):
    means = [s['mean'] for s in stats]
    ax.bar(range(len(labels)), means, yerr=_errors(stats), capsize=3, color=color)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=30, ha='right', fontsize=8)


def _grouped_bars(ax, records, metric, measure):
    # x: the task variant (p); one bar per algorithm, with its 95 % interval and seed count.
    variants = sorted({c.variant_label for c in records})
    algos = list(dict.fromkeys(c.algo for c in records))
    width = 0.8 / len(algos)
    for j, algo in enumerate(algos):
        stats, seeds = [], set()
        for variant in variants:
            runs = next((r for c, r in records.items()
                         if c.algo == algo and c.variant_label == variant), [])
            stats.append(_cell_stats(runs, metric, measure))
            seeds.add(len(runs))
        ax.bar(np.arange(len(variants)) + (j - (len(algos) - 1) / 2) * width,
               [s['mean'] for s in stats], width, yerr=_errors(stats), capsize=2,
               label=f'{algo} (n={"/".join(map(str, sorted(seeds)))} seeds)')
    ax.set_xticks(range(len(variants)))
    ax.set_xticklabels(variants)
    ax.legend(fontsize=7)


def figures_prop1(exp, out, records, root, steps) -> list[str]:
    """Fig. 2: the exact MC distance and optimal Q over p, and what trained agents pick."""
    from training import quantities
    plt = _pyplot()
    gamma = run_config(next(iter(records)), 0, steps).gamma
    grid = np.linspace(0.0, 0.99, 100)
    with open(out / 'exact.csv', 'w', newline='') as f:
        writer = csv.writer(f)
        writer.writerow(['p', 'mc_d_a1', 'mc_d_a2', 'q_a1', 'q_a2', 'regret_a1'])
        for p in np.round(np.linspace(0, 1, 21), 3):
            d = quantities.trap_mc_distances(p)
            q = quantities.trap_optimal_q(p, gamma)
            writer.writerow([p, d[0], d[1], f'{q[0]:.6g}', f'{q[1]:.6g}',
                             f'{quantities.trap_regret(p, gamma):.6g}'])
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    mc = np.array([quantities.trap_mc_distances(p) for p in grid])
    q = np.array([quantities.trap_optimal_q(p, gamma) for p in grid])
    axes[0].plot(grid, mc[:, 0], label='MC d(1, a1, 4)')
    axes[0].plot(grid, mc[:, 1], label='MC d(1, a2, 4)')
    axes[0].plot(grid, -q[:, 0], '--', label='-Q*(1, a1, 4)')
    axes[0].plot(grid, -q[:, 1], '--', label='-Q*(1, a2, 4)')
    axes[0].set_yscale('log')
    axes[0].set_xlabel('p')
    axes[0].set_title('exact (lower is preferred)')
    axes[0].legend(fontsize=7)
    _grouped_bars(axes[1], records, 'picks_a2', exp.measure)
    axes[1].set_title('trained: share of seeds picking a2 at state 1')
    axes[1].set_ylim(0, 1.05)
    _grouped_bars(axes[2], records, 'regret', exp.measure)
    ps = sorted({dict(c.variant).get('p') for c in records})
    axes[2].plot(range(len(ps)), [quantities.trap_regret(p, gamma) for p in ps], 'k_',
                 markersize=30, mew=2, label='regret of a1 (exact)')
    axes[2].legend(fontsize=7)
    axes[2].set_title('regret from the exact Q (95 % CI)')
    fig.tight_layout()
    fig.savefig(out / 'prop1.png', dpi=100)
    plt.close(fig)
    return [str(out / 'prop1.png'), str(out / 'exact.csv')]


def figures_prop2(exp, out, records, root, steps) -> list[str]:
    plt = _pyplot()
    cells = list(records)
    fig, axes = plt.subplots(1, len(cells), figsize=(3 * len(cells), 3.5), squeeze=False)
    for ax, cell in zip(axes[0], cells):
        names = ['d12', 'd26', 'd16']
        _bars(ax, names, [_cell_stats(records[cell], n) for n in names])
        exact = [_cell_stats(records[cell], n + '_exact')['mean'] for n in names]
        ax.plot(range(3), exact, 'r_', markersize=25, mew=2, label='exact')
        ax.set_title(f'{cell.algo} {cell.variant_label}', fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'prop2.png', dpi=100)
    plt.close(fig)
    return [str(out / 'prop2.png')]


def _curves(runs, key='eval_success', trials_per_seed: int = 0):
    """
    Mean and 95 % interval of a progress.csv column over seeds, at the shared env steps.

    With ``trials_per_seed`` (the evaluation episodes of a rate) the interval is Wilson's
    over every episode at that step; otherwise a t interval over the seeds.
    """
    series = [read_progress(r['run']) for r in runs
              if Path(r['run'], 'progress.csv').exists()]
    if not series:
        return [], [], [], []
    length = min(len(s) for s in series)
    x = [series[0][i]['env_steps'] for i in range(length)]
    stats = []
    for i in range(length):
        values = [s[i].get(key, math.nan) for s in series]
        if trials_per_seed:   # a rate: Wilson over every evaluation episode
            stats.append(cell_stats([{'success': v, 'episodes': trials_per_seed}
                                     for v in values], 'success'))
        else:
            stats.append(mean_ci(values))
    mean = [s['mean'] for s in stats]
    low = [s['low'] if math.isfinite(s['low']) else s['mean'] for s in stats]
    high = [s['high'] if math.isfinite(s['high']) else s['mean'] for s in stats]
    return x, mean, low, high


LINE_STYLES = ('-', '--', '-.', ':')
_UNSET = object()


def _has_curves(records) -> bool:
    return any(Path(r['run'], 'progress.csv').exists() for runs in records.values() for r in runs)


def _kept(path: Path, root) -> str:
    # Aggregating committed measures without their runs (their progress.csv): an empty plot
    # would replace the curves drawn when the runs were there.
    return f'{path} kept: no run under {Path(root) / "runs"} has a progress.csv'


def figures_success(exp, out, records, root, steps) -> list[str]:
    """
    Plot learning curves (Figs. 3, 4, 10 form): success vs env steps, mean and 95 % interval.

    A second row puts the same success against training wall-clock (each run's mean
    ``wall_s`` at the evaluation), what a user choosing between algorithms also pays. The
    band is Wilson's over every evaluation episode of the cell; styles differ per line so
    that none hides another; a budget below the paper's says "partial" in the title.
    """
    if not _has_curves(records):
        return [_kept(out / f'{exp.name}.png', root)]
    plt = _pyplot()
    panels = list(dict.fromkeys((c.task, c.variant) for c in records))
    columns = max(len(panels), 1)
    fig, axes = plt.subplots(2, columns, figsize=(6 * columns, 7.5), squeeze=False)
    seeds_in_panel: dict = {}
    for index, (cell, runs) in enumerate(records.items()):
        episodes = run_config(cell, 0, steps).eval_episodes
        x, mean, low, high = _curves(runs, 'eval_success', episodes)
        if not x:
            continue
        wall = np.array(_curves(runs, 'wall_s')[1]) / 60.0
        column = panels.index((cell.task, cell.variant))
        seeds_in_panel.setdefault(column, set()).add(len(runs))
        # What sets the cell apart: not its grid's budget or evaluation settings.
        changed = ','.join(f'{k}={v}' for k, v in cell.overrides
                           if k not in ('eval_every', 'eval_episodes')
                           and v not in (REDUCED.get(k, _UNSET), TOY.get(k, _UNSET)))
        label = f'{cell.algo}{" " + changed if changed else ""} (n={len(runs)} seeds)'
        style = LINE_STYLES[index % len(LINE_STYLES)]
        for ax, along in zip(axes[:, column], (np.array(x), wall)):
            line, = ax.plot(along, mean, style, label=label, marker='o', markersize=2)
            ax.fill_between(along, low, high, alpha=0.15, color=line.get_color())
    partial = steps < exp.paper_steps
    for column, (task, variant) in enumerate(panels):
        label = ','.join(f'{k}={v}' for k, v in variant)
        seeds = '/'.join(map(str, sorted(seeds_in_panel.get(column, {0}))))
        budget = (f'partial: {steps:g} of the paper\'s {exp.paper_steps:g} steps'
                  if partial else f'{steps:g} steps')
        for ax, xlabel in zip(axes[:, column], (
                'environment steps', 'training wall-clock [min], mean over seeds (seeds '
                'trained side by side share one clock)')):
            ax.set_xlabel(xlabel, fontsize=8)
            ax.set_ylabel('success rate')
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f'{exp.name}: {task}{" " + label if label else ""} (n={seeds}; '
                         f'{budget})', fontsize=9)
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f'{exp.name}.png', dpi=100)
    plt.close(fig)
    return [str(out / f'{exp.name}.png')]


def figures_predictions(exp, out, records, root, steps) -> list[str]:
    """Fig. 5 (per-bin predictions 5 and 10 steps apart), Fig. 13 (confusion), reliability."""
    plt = _pyplot()
    written = []
    for cell, runs in records.items():
        if not runs:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for ax, gap in zip(axes, (5, 10)):
            curves = np.array([r['arrays'][f'gap{gap}_mean'] for r in runs])
            bins = np.arange(1, curves.shape[1] + 1)
            ax.bar(bins, curves.mean(0), yerr=curves.std(0), capsize=2,
                   label='Eq. 6, Geom(gamma) prior (paper)')
            if all(f'gap{gap}_mean_replay_law' in r['arrays'] for r in runs):
                variant = np.array([r['arrays'][f'gap{gap}_mean_replay_law'] for r in runs])
                ax.plot(bins, variant.mean(0), 'o-', color='C1', ms=3,
                        label="Eq. 6, replay's offset law")
            ax.axvline(gap, color='r', ls='--', label=f'true offset {gap}')
            ax.set_xlabel('bin (steps; last = catch-all)')
            ax.set_ylabel('Eq. 6 probability')
            ax.legend(fontsize=7)
            ax.set_title(f'{cell.task}: goals {gap} steps ahead ({len(runs)} seeds)', fontsize=9)
        fig.tight_layout()
        path = out / f'fig5_{cell.task}.png'
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
        # Pool the seeds' (distribution, offset) pairs into one reliability diagram.
        dists, offsets = [], []
        for r in runs:
            npz = paths.pairs_file(out, Path(r['run']))
            if npz.exists():
                with np.load(npz) as data:
                    dists.append(data['distributions'])
                    offsets.append(data['offsets'])
        if dists:
            pooled = calibration.offset_ece(np.concatenate(dists), np.concatenate(offsets))
            path = out / f'fig13_reliability_{cell.task}.png'
            calibration.plot_reliability(
                pooled, path, f'{cell.task}: P(H <= k), {pooled["count"]} pairs, '
                f'{len(runs)} seeds')
            written.append(str(path))
    return written


def figures_optimisation(exp, out, records, root, steps) -> list[str]:
    if not _has_curves(records):
        return [_kept(out / 'fig8.png', root)]
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(OPTIMISATION_KEYS), figsize=(16, 3.5))
    for ax, key in zip(axes, OPTIMISATION_KEYS):
        for cell, runs in records.items():
            x, mean, low, high = _curves(runs, key)
            if x and np.any(np.isfinite(mean)):
                ax.plot(x, mean, label=f'{cell.algo} (n={len(runs)} seeds)')
                ax.fill_between(x, low, high, alpha=0.2)
        ax.set_title(key)
        ax.set_xlabel('environment steps')
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'fig8.png', dpi=100)
    plt.close(fig)
    return [str(out / 'fig8.png')]


def figures_offsets(exp, out, records, root, steps) -> list[str]:
    plt = _pyplot()
    cells = [c for c in records if records[c]]
    if not cells:
        return []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    labels, stats = [], []
    for cell in cells:
        for key in ('ece_geometric', 'ece_replay_law'):
            labels.append(f'{cell.task}\n{key[4:]}')
            stats.append(_cell_stats(records[cell], key))
    _bars(axes[0], labels, stats)
    axes[0].set_title('offset ECE of Eq. 6 (95 % CI)')
    # The tasks' laws nearly coincide (same episode length, same gamma): open markers of
    # falling size and their own styles, so no line hides another.
    for index, cell in enumerate(cells):
        prior = np.array([r['arrays']['replay_prior'] for r in records[cell]]).mean(0)
        axes[1].plot(np.arange(1, len(prior) + 1), prior, LINE_STYLES[index % len(LINE_STYLES)],
                     marker='os^v'[index % 4], markersize=8 - 3 * (index % 2), fillstyle='none',
                     label=f'replay law, {cell.task}')
    geometric = records[cells[0]][0]['arrays']['geometric_prior']
    axes[1].plot(np.arange(1, len(geometric) + 1), geometric, 'k--', label='Geom(gamma)')
    axes[1].set_yscale('log')
    axes[1].set_xlabel('offset bin (last = catch-all)')
    axes[1].set_title('law of the relabelled offset')
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'offsets.png', dpi=100)
    plt.close(fig)
    return [str(out / 'offsets.png')]


FIGURES = {'prop1': figures_prop1, 'prop2': figures_prop2, 'success': figures_success,
           'predictions': figures_predictions, 'optimisation': figures_optimisation,
           'offsets': figures_offsets}
