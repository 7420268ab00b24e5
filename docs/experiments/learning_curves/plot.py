"""
Success against env steps and against wall-clock on this machine, per object task.

Reads the committed progress.csv copies of the runs behind the shipped checkpoints and the
campaign (training-time evaluations, 20 episodes each) and writes docs/learning_curves.png,
with the success each task is held to (about the paper's DNCE level). Run from the
repository root:
    python docs/experiments/learning_curves/plot.py
"""
import csv
from pathlib import Path

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

EXPERIMENTS = Path(__file__).resolve().parent.parent
OUT = EXPERIMENTS.parent / 'learning_curves.png'
# (task, the level it is held to, [(label, progress files in order, style)])
PANELS = [
    ('fetch_push', 0.6, [
        ('Table 1 (1 update per env step), seed 0',
         ['fetch_push_relabel/full_seed0.csv', 'campaign_fetch_push_dnce/progress.csv'], 'C3-'),
        ('--profile wallclock (1 per 4 env steps), seed 0',
         ['campaign_fetch_push_utd025/progress.csv'], 'C0-')]),
    ('sawyer_push', 0.5, [
        ('Table 1 to 1.2e5, then the campaign (1 per 4 env steps, 1 per step from 3.3e5), '
         'seed 0', ['fetch_push_relabel/sawyer_push_full_seed0.csv',
                    'campaign_sawyer_push/progress.csv'], 'C3-')]),
    ('sawyer_bin', 0.4, [
        ('Table 1, seed 0', ['fetch_push_relabel/sawyer_bin_full_seed0.csv'], 'C3-')]),
]


def read(files):
    steps, hours, success = [], [], []
    for name in files:
        path = EXPERIMENTS / name
        if not path.exists():
            continue
        for row in csv.DictReader(open(path)):
            if steps and int(row['env_steps']) <= steps[-1]:
                continue   # a resumed run repeats no evaluation
            steps.append(int(row['env_steps']))
            hours.append(float(row['wall_s']) / 3600)
            success.append(float(row['eval_success']))
    return steps, hours, success


def main():
    fig, axes = plt.subplots(2, len(PANELS), figsize=(5.5 * len(PANELS), 7), squeeze=False)
    for column, (task, level, runs) in enumerate(PANELS):
        for label, files, style in runs:
            steps, hours, success = read(files)
            if not steps:
                continue
            axes[0, column].plot(steps, success, style, marker='o', markersize=2, label=label)
            axes[1, column].plot(hours, success, style, marker='o', markersize=2, label=label)
        for ax, xlabel in zip(axes[:, column], ('environment steps',
                                                'training wall-clock [h], 2-core CPU')):
            ax.axhline(level, color='k', ls=':', lw=1, label=f'held to {level:g} (~ the paper)')
            ax.set_ylim(-0.02, 1.02)
            ax.set_xlabel(xlabel)
            if xlabel == 'environment steps':
                ax.ticklabel_format(style='sci', axis='x', scilimits=(0, 0))
            ax.set_ylabel('success (training-time eval, 20 episodes)')
            ax.set_title(f'{task} (DNCE, n = 1 seed per line)', fontsize=10)
            ax.legend(fontsize=7, loc='upper left')
    fig.tight_layout()
    fig.savefig(OUT, dpi=100)
    print(OUT)


if __name__ == '__main__':
    main()
