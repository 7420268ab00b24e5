"""
fetch_push success against env steps: the old relabelling beside the official one.

Reads the committed progress.csv copies in this directory (old_seed{0,1,2}.csv: goals with
the block position in both position slots; full_seed0.csv: the whole future state) and
writes fetch_push_relabel.png. Run from the repository root:
    python docs/experiments/fetch_push_relabel/plot.py
"""
import csv
from pathlib import Path

import matplotlib
matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).parent


def read(name):
    rows = list(csv.DictReader(open(HERE / name)))
    return ([int(r['env_steps']) for r in rows], [float(r['eval_success']) for r in rows],
            [float(r['eval_final_distance']) for r in rows])


fig, (ax_s, ax_d) = plt.subplots(1, 2, figsize=(11, 4))
for name, label, style in [('old_seed0.csv', 'block in both slots, seed 0', 'C0:'),
                           ('old_seed1.csv', 'block in both slots, seed 1', 'C0--'),
                           ('old_seed2.csv', 'block in both slots, seed 2', 'C0-'),
                           ('full_seed0.csv', 'whole future state (official), seed 0', 'C3-')]:
    if not (HERE / name).exists():
        continue
    steps, success, distance = read(name)
    ax_s.plot(steps, success, style, label=label)
    ax_d.plot(steps, distance, style, label=label)
ax_s.axhline(0.10, color='grey', lw=0.8)
ax_s.text(0, 0.06, 'floor: the 2 of 20 goals inside the radius at the start', color='grey',
          fontsize=8)
ax_s.set(xlabel='env steps', ylabel='success (20 evaluation episodes)', ylim=(0, 1),
         title='fetch_push, DNCE (Table 1), bf16, one CPU thread')
ax_d.set(xlabel='env steps', ylabel="block's final distance to the goal [m]",
         title='where the block ends')
ax_s.legend(fontsize=8)
fig.tight_layout()
fig.savefig(HERE / 'fetch_push_relabel.png', dpi=110)
print('wrote', HERE / 'fetch_push_relabel.png')
