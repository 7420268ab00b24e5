"""``dnce experiment``: exact toy values, aggregation, resume rules, Ray, prop1 end to end."""
import csv
import dataclasses
import json

import numpy as np
import pytest

from dnce_ros.cli import main as cli
from dnce_ros.cli.common import parse_seeds
from sim_bridge import tasks
from sim_bridge.toy import ChainTask, TrapTask
from training import quantities
from training.experiments import figures, grid, paths, runner, stats


@pytest.mark.parametrize('p', [0.0, 0.1, 0.5, 0.9, 0.98])
def test_prop1_closed_forms_match_the_transition_table(p):
    env = TrapTask(tasks.get_spec('toy_trap'), p=p, gamma=0.99)
    q = env.optimal_q(goal=3)[0]
    assert tuple(q) == pytest.approx(quantities.trap_optimal_q(p, 0.99))
    assert q[1] - q[0] == pytest.approx(quantities.trap_regret(p, 0.99))
    d_a1, d_a2 = quantities.trap_mc_distances(p)
    assert env.mc_distance(0, 3, first_action=1) == pytest.approx(d_a2)
    assert env.mc_distance(0, 3, first_action=0) == pytest.approx(d_a1)
    assert quantities.trap_regret(0.1, 0.99) == pytest.approx(88.11)


@pytest.mark.parametrize('p', [0.1, 0.5, 0.9])
def test_prop2_closed_forms_match_the_transition_table(p):
    env = ChainTask(tasks.get_spec('toy_chain'), p=p)
    exact = quantities.chain_mc_distances(p)
    assert env.mc_distance(0, 1) == pytest.approx(exact['d12'])
    assert env.mc_distance(1, 5) == pytest.approx(exact['d26'])
    assert env.mc_distance(0, 5) == pytest.approx(exact['d16'])
    assert exact['d16'] > exact['d12'] + exact['d26']   # the triangle inequality fails


def test_exact_eq6_by_hand():
    # 1 -> 2 surely, 2 absorbing: from 1, goal 2 is there at every k >= 1, so Eq. 6 is the
    # prior itself; goal 2 from 1 in the chain of Prop. 2 only at k = 1.
    chain = np.array([[0.0, 1.0], [0.0, 1.0]])
    np.testing.assert_allclose(quantities.exact_eq6(chain, 0, 1, 3, 0.5), [0.5, 0.25, 0.25])
    assert quantities.chain_eq6_distances(0.3, 0.99, 21)['d12'] == pytest.approx(1.0)
    # With episodes ending at the goal only first visits count: d(2,6) is one step.
    first = quantities.chain_eq6_distances(0.3, 0.99, 21, first_visit=True)
    assert first['d26'] == pytest.approx(1.0)
    assert 2.0 < first['d16'] <= quantities.chain_mc_distances(0.3)['d16']


def test_mean_ci_against_a_hand_computation():
    # t_{0.975, 3} = 3.182446, s = sqrt(5/3): half width 3.182446 * 1.290994 / 2 = 2.054260.
    ci = stats.mean_ci([1, 2, 3, 4])
    assert ci['mean'] == 2.5 and ci['n'] == 4
    assert ci['half'] == pytest.approx(2.054260, abs=1e-6)
    assert ci['low'] == pytest.approx(2.5 - 2.054260, abs=1e-6)
    # t_{0.975, 1} = 12.706205: [0, 1] gives 12.706205 * 0.707107 / sqrt(2) = 6.353102.
    assert stats.mean_ci([0, 1, float('nan')])['half'] == pytest.approx(6.353102, 1e-6)
    one = stats.mean_ci([0.3])
    assert one['mean'] == 0.3 and one['n'] == 1 and np.isnan(one['half'])
    assert stats.mean_ci([])['n'] == 0


def test_parse_seeds():
    assert parse_seeds(['3']) == [3]
    assert parse_seeds(['2-4']) == [2, 3, 4]
    assert parse_seeds(['0', '5', '7']) == [0, 5, 7]
    for bad in ('x', '1,1', '-2', '4-2'):
        with pytest.raises(ValueError, match='--seeds'):
            parse_seeds([bad])


def test_list_and_unknown_name(capsys):
    assert cli.main(['experiment', '--list']) == 0
    listed = capsys.readouterr().out
    for name in ('prop1', 'prop2', 'maze', 'fetch_reach_all', 'predictions', 'optimisation',
                 'offsets', 'fig3', 'fig4', 'fig6', 'fig7', 'fig9', 'fig11', 'fig12'):
        assert name in listed
    assert cli.main(['experiment', 'prop3']) == 2
    assert 'valid experiments: prop1, prop2, maze' in capsys.readouterr().err


def test_variant_tasks_are_named_by_value_and_keep_the_default_name():
    registry = dict(tasks.SPECS)
    assert tasks.variant_name('toy_trap', (('p', 0.1),)) == 'toy_trap'
    name = tasks.variant_name('toy_trap', (('p', 0.5),))
    assert name == 'toy_trap@p=0.5' and tasks.make(name).p == 0.5
    assert tasks.get_spec(name).name == name
    assert tasks.get_spec(name).state_dim == tasks.get_spec('toy_trap').state_dim
    with pytest.raises(ValueError, match='no parameter'):
        tasks.variant_name('toy_trap', (('q', 1),))
    with pytest.raises(KeyError, match='not key=value'):
        tasks.make('toy_trap@p')
    # end_at_goal: the episode ends at the first visit of the goal (1 -> 3 -> 4 -> 6 at p=0).
    env = tasks.make(tasks.variant_name('toy_chain', (('p', 0.0), ('end_at_goal', True))))
    env.reset(seed=0)
    assert [env.step(0)[2] for _ in range(3)] == [False, False, True]
    assert tasks.SPECS == registry   # nothing was registered


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_prop1_tiny_end_to_end_resume_rules_and_partial_grid(tmp_path, capsys):
    exp = grid.get('prop1')
    result = runner.run_grid(exp, tmp_path, seeds=[0], steps=120, progress=False)
    assert not result['incomplete']
    rows = _rows(tmp_path / 'prop1' / 'results.csv')
    picks = [r for r in rows if r['metric'] == 'picks_a2']
    assert len(picks) == len(exp.cells) == 12
    assert {r['algo'] for r in picks} == {'mc_regression', 'distance_classifier', 'cnce',
                                          'dnce'}
    assert all(r['seeds'] == '1' and r['complete'] == '1' for r in picks)
    regret = {(r['variant'], r['algo']): float(r['mean']) for r in rows
              if r['metric'] == 'regret_a1_exact'}
    assert regret[('p=0.1', 'dnce')] == pytest.approx(88.11)
    assert (tmp_path / 'prop1' / 'prop1.png').exists()
    # Again without --resume: refused; with --resume and another budget: refused, naming it.
    with pytest.raises(runner.GridMismatch, match='pass --resume'):
        runner.run_grid(exp, tmp_path, seeds=[0], steps=120, progress=False)
    with pytest.raises(runner.GridMismatch, match="steps: 120 in the directory, 130 now"):
        runner.run_grid(exp, tmp_path, seeds=[0], steps=130, resume=True, progress=False)
    assert cli.main(['experiment', 'prop1', '--seeds', '0-1', '--steps', '120', '--out',
                     str(tmp_path), '--resume', '--no-progress']) == 2
    err = capsys.readouterr().err.strip()
    assert '\n' not in err and 'seeds: [0] in the directory, [0, 1] now' in err
    # --resume with the same grid: nothing is retrained (measures are kept).
    again = runner.run_grid(exp, tmp_path, seeds=[0], steps=120, resume=True,
                            progress=False)
    assert len(again['rows']) == len(result['rows'])
    # A partial grid shows its seed count and is never complete.
    partial = runner.aggregate(exp, tmp_path, seeds=[0, 1])
    assert len(partial['incomplete']) == 12
    rows = _rows(tmp_path / 'prop1' / 'results.csv')
    assert all(r['seeds'] == '1' and r['seeds_expected'] == '2' and r['complete'] == '0'
               for r in rows)


def test_a_panel_of_a_grid_has_its_own_results_and_shares_the_runs(tmp_path, capsys):
    panel = grid.get('predictions').only_tasks(['maze2d_stochastic'])
    assert panel.name == 'predictions-maze2d_stochastic'
    assert [c.task for c in panel.cells] == ['maze2d_stochastic']
    assert panel.cells[0] in grid.get('predictions').cells   # same config, same runs
    with pytest.raises(ValueError, match='has no task fetch_push; its tasks: fetch_reach, '
                                         'maze2d_stochastic'):
        grid.get('predictions').only_tasks(['fetch_push'])
    assert cli.main(['experiment', 'fig6', '--tasks', 'toy_trap', '--out', str(tmp_path)]) == 2
    assert 'experiment fig6 has no task toy_trap' in capsys.readouterr().err
    # The whole grid trains; its panel (here: its one task) measures the same runs again.
    whole = ['experiment', 'prop2', '--seeds', '0', '--steps', '120', '--out', str(tmp_path),
             '--no-progress']
    assert cli.main(whole) == 0
    run = paths.run_dir(tmp_path, grid.get('prop2').cells[0], 0, 120)
    trained = (run / 'checkpoint.safetensors').stat().st_mtime_ns
    assert cli.main(whole + ['--tasks', 'toy_chain', '--no-train']) == 0
    assert (run / 'checkpoint.safetensors').stat().st_mtime_ns == trained
    rows = _rows(tmp_path / 'prop2-toy_chain' / 'results.csv')
    assert {r['experiment'] for r in rows} == {'prop2-toy_chain'}
    assert all(r['complete'] == '1' for r in rows)
    assert _rows(tmp_path / 'prop2' / 'results.csv')   # the whole grid's results stay


def test_some_curves_of_a_grid_are_a_grid_of_their_own(tmp_path, capsys):
    whole = grid.get('prop1')
    algos = list(dict.fromkeys(c.algo for c in whole.cells))
    part = whole.only_algos([algos[0]])
    assert part.name == f'prop1-{algos[0]}' and part.cells
    assert {c.algo for c in part.cells} == {algos[0]} and set(part.cells) <= set(whole.cells)
    with pytest.raises(ValueError, match=f'has no algorithm td3; its algorithms: {algos[0]}'):
        whole.only_algos(['td3'])
    assert cli.main(['experiment', 'fig6', '--algos', 'td3', '--out', str(tmp_path)]) == 2
    assert 'experiment fig6 has no algorithm td3' in capsys.readouterr().err


def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    from training.trainer import train
    cell = grid.get('prop2').cells[0]
    directory = paths.run_dir(tmp_path, cell, 0, 200)
    # A run killed after its checkpoint at 100 steps: no summary.json.
    train(dataclasses.replace(grid.run_config(cell, 0, 200), total_env_steps=100),
          directory, progress=False)
    (directory / 'summary.json').unlink()
    (tmp_path / 'prop2').mkdir()
    record = runner.run_one(str(tmp_path), 'prop2', 'prop2', cell, 0, 200)
    steps = [r['env_steps'] for r in _rows(directory / 'progress.csv')]
    assert steps == ['100', '200']   # continued, not restarted
    assert record['env_steps'] == 200 and 'triangle_gap' in record
    # --no-train: a run that has not been trained is left out, not started.
    with pytest.raises(runner.NotTrained):
        runner.run_one(str(tmp_path), 'prop2', 'prop2', cell, 1, 200, train_missing=False)
    assert not paths.run_dir(tmp_path, cell, 1, 200).exists()


def test_a_cells_seeds_train_in_one_process_each_as_its_own_run(
        tmp_path, monkeypatch):
    from training import trainer
    calls = []
    real = trainer.train_runs

    def recording(configs, dirs, **kwargs):
        calls.append(([(c.algo, c.seed) for c in configs], kwargs['resume']))
        return real(configs, dirs, **kwargs)
    monkeypatch.setattr(trainer, 'train_runs', recording)
    exp = dataclasses.replace(grid.get('prop2'), cells=grid.get('prop2').cells[:2])
    assert [c.algo for c in exp.cells] == ['mc_regression', 'dnce']
    runner.run_grid(exp, tmp_path, seeds=[0, 1], steps=100, progress=False)
    # dnce trains its two seeds in one process; mc_regression seed after seed (seed-major).
    assert sorted(calls) == sorted([([('mc_regression', 0)], False),
                                    ([('mc_regression', 1)], False),
                                    ([('dnce', 0), ('dnce', 1)], False)])
    for seed in (0, 1):
        summary = json.loads((paths.run_dir(tmp_path, exp.cells[1], seed, 100)
                              / 'summary.json').read_text())
        # On a CPU in fp32 the dnce agents update one by one (engine_checks.batching_pays).
        assert (summary['seed'], summary['env_steps'], summary['batched']) == (seed, 100, False)


def test_unreachable_ray_address_is_one_line_and_starts_nothing(tmp_path, capsys):
    exp = grid.get('prop2')
    with pytest.raises(ConnectionError, match='cannot reach Ray at 127.0.0.1:9'):
        runner.run_grid(exp, tmp_path / 'a', ray_address='127.0.0.1:9', progress=False)
    assert not (tmp_path / 'a').exists()
    assert cli.main(['experiment', 'prop2', '--out', str(tmp_path / 'b'), '--ray',
                     '127.0.0.1:9']) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('dnce experiment: cannot reach Ray') and '\n' not in err
    assert not (tmp_path / 'b').exists()


def test_ray_runs_the_same_grid_as_a_local_run(tmp_path, monkeypatch):
    ray = pytest.importorskip('ray')
    base = grid.get('prop2')
    # One cell: Ray's start and a worker's imports are most of this test's time.
    tiny = dataclasses.replace(base, name='tiny_prop2', cells=base.cells[2:3])
    monkeypatch.setitem(grid.EXPERIMENTS, 'tiny_prop2', tiny)
    local = runner.run_grid(tiny, tmp_path / 'local', seeds=[0], steps=60,
                            progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = runner.run_grid(tiny, tmp_path / 'ray', seeds=[0], steps=60,
                                 ray_address='local', progress=False)
    finally:
        ray.shutdown()
    runs = sorted(p.name for p in (tmp_path / 'local' / 'runs').iterdir())
    assert runs == sorted(p.name for p in (tmp_path / 'ray' / 'runs').iterdir())
    assert len(runs) == 1
    skip = {'train_wall_s', 'measure_wall_s'}

    def table(result):
        return {(r['task'], r['variant'], r['algo'], r['metric']): round(r['mean'], 5)
                for r in result['rows'] if r['metric'] not in skip}
    assert table(local) == table(remote) and not remote['incomplete']
    summary = json.loads((tmp_path / 'ray' / 'tiny_prop2' / 'grid.json').read_text())
    assert summary['experiment'] == 'tiny_prop2'


def test_success_figure_plots_each_cell_against_env_steps_and_wall_clock(tmp_path,
                                                                         monkeypatch):
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    kept = []
    monkeypatch.setattr(plt, 'close', kept.append)
    exp = grid.get('fig6')
    cell = exp.cells[0]
    runs = []
    for seed, wall in ((0, (60.0, 180.0)), (1, (120.0, 300.0))):
        run = tmp_path / f'seed{seed}'
        run.mkdir()
        with open(run / 'progress.csv', 'w', newline='') as f:
            writer = csv.writer(f)
            writer.writerow(['env_steps', 'wall_s', 'eval_success'])
            writer.writerows([[5000, wall[0], 0.2 * seed], [10000, wall[1], 0.5]])
        runs.append({'run': str(run)})
    written = figures.figures_success(exp, tmp_path, {cell: runs}, tmp_path, 10000)
    assert written == [str(tmp_path / 'fig6.png')] and (tmp_path / 'fig6.png').exists()
    steps_ax, wall_ax = kept[0].axes[0], kept[0].axes[1]
    for ax, x in ((steps_ax, [5000, 10000]), (wall_ax, [1.5, 4.0])):  # minutes, mean of seeds
        line = ax.get_lines()[0]
        np.testing.assert_allclose(line.get_xdata(), x)
        np.testing.assert_allclose(line.get_ydata(), [0.1, 0.5])
    assert 'wall-clock' in wall_ax.get_xlabel()


def test_aggregating_measures_without_their_runs_keeps_the_drawn_figure(tmp_path):
    exp = grid.get('fig6')
    drawn = tmp_path / 'fig6.png'
    drawn.write_bytes(b'the curves drawn when the runs were there')
    runs = [{'run': str(tmp_path / 'runs' / 'gone' / 'seed0')}]
    written = figures.figures_success(exp, tmp_path, {exp.cells[0]: runs}, tmp_path, 10000)
    assert drawn.read_bytes() == b'the curves drawn when the runs were there'
    assert len(written) == 1 and 'kept' in written[0] and 'progress.csv' in written[0]


def test_fig6_judges_its_exception_on_fetch_reach_and_its_claim_elsewhere():
    from training.experiments.runner import _verdicts
    exp = grid.get('fig6')
    measured = {'success': 1.0, 'episodes': 50, 'arrays': {'last_evals': [1.0, 1.0, 1.0]}}
    records = {c: [dict(measured, seed=s) for s in range(5)] for c in exp.cells
               if c.task in ('fetch_reach', 'fetch_push')}
    rows = {(r['task'], r['relation']): r['verdict'] for r in _verdicts(exp, records, [])}
    # Equal success on both tasks: the exception holds on fetch_reach, the claim fails on push.
    assert rows == {('fetch_reach', 'equal'): 'reproduced',
                    ('fetch_push', 'greater'): 'partial'}
