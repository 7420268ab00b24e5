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
