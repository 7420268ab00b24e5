"""``dnce bench env`` prints its table and ends with one JSON line, ratios first."""
import json

from dnce_ros.cli.main import main as dnce_main


def test_bench_env_prints_a_table_then_json(capsys):
    assert dnce_main(['bench', 'env', '--steps', '30', '--tasks', 'toy_trap',
                     'maze2d_stochastic']) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split()[:2] == ['task', 'raw/s']
    assert [line.split()[0] for line in lines[1:3]] == ['toy_trap', 'maze2d_stochastic']
    figures = json.loads(lines[-1])
    assert next(iter(figures)) == 'overhead_ratio'
    assert set(figures['overhead_ratio']) == {'toy_trap', 'maze2d_stochastic'}


def test_bench_env_refuses_an_unknown_task(capsys):
    assert dnce_main(['bench', 'env', '--tasks', 'nope']) == 2
    assert 'valid tasks: fetch_reach' in capsys.readouterr().err
