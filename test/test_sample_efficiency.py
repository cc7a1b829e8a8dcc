"""
The sample-efficiency harness: a tiny grid in the reference transport, resumed without rerunning.

Learning quality is not checked here (that is what the harness measures); the checks are that a
grid runs, that finished cells are skipped on a second invocation, and that the aggregate holds
quartiles consistent with the per-run metrics.
"""

import json

from csil_ros.bench.sample_efficiency import cell_summary, main, parse_override
import numpy as np
import pytest

TINY = ['--set', 'learner.bc.steps=100', '--set', 'learner.critic_pretrain.steps=100',
        '--set', 'learner.min_online_transitions=200', '--set', 'policy.eval_every_steps=200',
        '--set', 'policy.eval_episodes=2']


def test_cell_summary_quartiles():
    """Median, quartiles and the highest 25th percentile over seeds, step by step."""
    curves = {0: [(0, 0.2), (100, 0.5)], 1: [(0, 0.4), (100, 0.7)], 2: [(0, 0.3), (100, 0.9)]}
    cell = cell_summary(curves)
    assert cell['env_steps'] == [0, 100]
    assert cell['median'] == [0.3, 0.7]
    assert cell['bc_median'] == 0.3
    assert cell['final_q25'] == pytest.approx(np.percentile([0.5, 0.7, 0.9], 25))
    assert cell['highest_q25'] == pytest.approx(np.percentile([0.5, 0.7, 0.9], 25))


def test_override_parsing():
    """section.dotted.name=yaml-value; anything else is refused."""
    assert parse_override('learner.bc.steps=50') == ('learner', 'bc.steps', 50)
    assert parse_override('replay.bags=[a, b]') == ('replay', 'bags', ['a', 'b'])
    with pytest.raises(Exception):
        parse_override('learner=5')


def test_tiny_grid_runs_and_resumes(tmp_path, capsys):
    """Two seeds of CSIL on push; the second invocation reruns nothing."""
    args = ['--transport', 'reference', '--methods', 'csil', '--seeds', '0', '1',
            '--env-steps', '400', '--results', str(tmp_path), '--json'] + TINY
    assert main(args) == 0
    first = capsys.readouterr().out
    assert first.count('running push d10 csil') == 2
    aggregate = json.loads(first.strip().splitlines()[-1])
    (cell,) = aggregate['cells']
    assert cell['env_steps'] == [0, 200, 400] and cell['seeds'] == [0, 1]
    finals = [json.loads((tmp_path / 'push' / 'd10' / 'csil' / f's{s}' / 'metrics.json')
                         .read_text())['evaluations'][-1]['eval_success_rate'] for s in (0, 1)]
    assert cell['final_median'] == pytest.approx(np.median(finals))
    assert (tmp_path / 'push_d10.png').stat().st_size > 10_000
    assert main(args) == 0
    assert 'running' not in capsys.readouterr().out
