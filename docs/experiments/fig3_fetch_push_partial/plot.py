"""Fig. 3, fetch_push panel so far: training-time success (20 episodes) against env steps."""
import csv
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
from matplotlib import pyplot as plt  # noqa: E402

HERE = Path(__file__).parent
RUNS = [('dnce seed 0 (shipped run)', HERE.parent / 'fetch_push_relabel' / 'full_seed0.csv'),
        ('dnce seed 1', HERE / 'dnce_seed1.csv'),
        ('mc_regression seed 1', HERE / 'mc_regression_seed1.csv')]

fig, ax = plt.subplots(figsize=(6, 3.6))
for label, path in RUNS:
    rows = list(csv.DictReader(open(path)))
    ax.plot([int(r['env_steps']) for r in rows], [float(r['eval_success']) for r in rows],
            marker='.', label=label)
ax.axhline(0.1, color='grey', lw=0.8, ls=':', label='goals met at onset (floor)')
ax.set_xlabel('environment steps')
ax.set_ylabel('evaluation success (20 episodes)')
ax.set_title('Fig. 3, fetch_push: DNCE against MC distance regression')
ax.set_ylim(-0.02, 0.6)
ax.grid(alpha=0.3)
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(HERE / 'fig3_fetch_push_partial.png', dpi=110)

# The verdict rule on what exists: one seed a side, each the 100 held-out episodes of
# `dnce eval --episodes 100` (DNCE: the shipped fetch_push checkpoint, 3.6e5 env steps; MC
# regression: its 1.7e5-step checkpoint). No last evaluations are recorded with them, so
# neither curve counts as levelled off.
from training.experiments.verdicts import Claim, Side, compare  # noqa: E402

result = compare(Claim('dnce', 'mc_regression', 'greater', 'Fig. 3: DNCE beats MC regression'),
                 Side((0.68,), (100,)), Side((0.02,), (100,)), floor=0.02)
with open(HERE / 'verdicts.csv', 'w', newline='') as f:
    writer = csv.writer(f)
    writer.writerow(['claim', 'task', 'verdict', 'difference', 'success_a', 'success_b',
                     'wilson_a', 'wilson_b', 'seeds_a', 'seeds_b', 'levelled'])
    writer.writerow([result['claim'], 'fetch_push', result['verdict'],
                     round(result['difference'], 3), result['success_a'], result['success_b'],
                     [round(x, 3) for x in result['wilson_a']],
                     [round(x, 3) for x in result['wilson_b']], 1, 1, False])
