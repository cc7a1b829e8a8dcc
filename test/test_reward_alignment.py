"""`csil-ros bench reward-alignment`: the rank statistics, and one tiny CSIL run measured."""

import contextlib
import io
import json

from csil_ros.bench import reward_alignment, sample_efficiency
import numpy as np
import pytest
from tiny_runs import TINY_PUSH_RUN as TINY


def test_ranks_spearman_and_auc():
    assert reward_alignment.average_ranks([3.0, 1.0, 3.0, 2.0]).tolist() == [2.5, 0.0, 2.5, 1.0]
    x = np.array([0.3, -2.0, 5.0, 1.0, 4.0])
    assert reward_alignment.spearman(x, np.exp(x)) == pytest.approx(1.0)
    assert reward_alignment.spearman(x, -x ** 3) == pytest.approx(-1.0)
    assert reward_alignment.spearman(x, np.ones(5)) is None
    success = np.array([False, False, True, False, True])
    assert reward_alignment.auc(x, success) == pytest.approx(1.0)  # 5.0 and 4.0 are the top two
    assert reward_alignment.auc(-x, success) == pytest.approx(0.0)
    assert reward_alignment.auc(np.zeros(5), success) == pytest.approx(0.5)
    assert reward_alignment.auc(x, np.zeros(5, dtype=bool)) is None
    # The success (1.0) is above one of the three failures (0.0): U = 1 of n+ n- = 3.
    assert reward_alignment.auc([1.0, 0.0, 2.0, 3.0], [True, False, False, False]) == \
        pytest.approx(1 / 3)


@pytest.fixture(scope='module')
def tiny_runs(tmp_path_factory):
    """Return the results folder of tiny CSIL (HetStat, flow matching) and SQIL runs on push."""
    results = tmp_path_factory.mktemp('alignment_runs')
    common = ['--tasks', 'push', '--transport', 'reference', '--seeds', '0', '--env-steps', '220',
              '--results', str(results)] + TINY
    with contextlib.redirect_stdout(io.StringIO()):
        assert sample_efficiency.main(['--methods', 'csil', 'sqil'] + common) == 0
        assert sample_efficiency.main(['--methods', 'csil', '--policy-kinds', 'flow_matching']
                                      + common) == 0
    return results


def test_a_csil_run_is_scored_by_both_reward_models_without_touching_its_folder(
        tiny_runs, tmp_path, capsys):
    run = tiny_runs / 'push' / 'd10' / 'csil' / 's0'
    before = {p.name: p.stat().st_mtime_ns for p in run.iterdir()}
    args = ['--run', str(run), '--episodes', '3', '--noise', '0.2', '--json']
    assert reward_alignment.main(args) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(report['behaviours']) == ['pi_BC mode', 'pi_BC sampled', 'pi_BC mode + noise 0.2',
                                          'finetuned actor mode', 'expert', 'random']
    assert report['updates'] == 21 and report['task'] == 'push' and report['success_task']
    assert set(report['alignment']) == {'pi_BC', 'refined'}  # 21 refinements moved it
    for stats in report['alignment'].values():
        assert stats['all']['episodes'] == 18 and stats['near_bc']['episodes'] == 9
        for group in stats.values():
            assert group['auc'] is None or 0.0 <= group['auc'] <= 1.0
            assert all(v is None or -1.0 <= v <= 1.0
                       for v in (group['spearman'], group['spearman_per_step']))
    behaviours = report['behaviours']
    assert behaviours['expert']['score_mean'] == 1.0  # the scripted demonstrator
    assert behaviours['expert']['outcomes'] == {'success': 3}
    for row in json.loads((run / 'reward_alignment' / 'reward_alignment.json').read_text())[
            'episodes']:
        assert (row['outcome'] == 'success') == row['success']
        assert row['outcome'] in ('success', 'reached, left', 'pushed, missed', 'puck not moved')
    assert behaviours['pi_BC mode']['bc_fit']['action_error'] < 1e-6  # it acts at the mode
    assert 0.0 < behaviours['pi_BC mode']['bc_fit']['action_std'] < 1.0
    assert behaviours['random']['bc_fit']['action_error'] > 0.1
    assert all(set(b['alignment']) == {'pi_BC', 'refined'} for b in behaviours.values())

    out = run / 'reward_alignment'
    full = json.loads((out / 'reward_alignment.json').read_text())
    bc_episodes = [r for r in full['episodes'] if r['behaviour'] == 'pi_BC mode']
    bc_evaluation = json.loads((run / 'progress.json').read_text())['bc']
    # pi_BC's first episodes are the run's BC evaluation, on the same seeds.
    assert [r['return'] for r in bc_episodes[:2]] == pytest.approx(bc_evaluation['returns'])
    assert (out / 'reward_alignment.png').stat().st_size > 10_000
    assert sorted(p.name for p in out.iterdir()) == ['reward_alignment.json',
                                                     'reward_alignment.png']
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir() if p != out} == before

    assert reward_alignment.main(args) == 0  # everything random is seeded
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == report


def test_runs_without_pi_bc_as_reward_are_refused(tiny_runs, tmp_path, capsys):
    sqil = tiny_runs / 'push' / 'd10' / 'sqil' / 's0'
    assert reward_alignment.main(['--run', str(sqil), '--out', str(tmp_path)]) == 2
    assert 'a coherent method after BC is needed' in capsys.readouterr().err
    assert reward_alignment.main(['--run', str(tmp_path / 'missing')]) == 2
    assert 'config.yaml' in capsys.readouterr().err
    assert not (tmp_path / 'missing').exists()  # a mistyped folder is not made


def test_a_finetuned_flow_matching_run_is_scored_too(tiny_runs, tmp_path, capsys):
    """Its mode integrates the velocity network: the rollouts must not build a graph."""
    run = tiny_runs / 'push' / 'd10' / 'csil-flow_matching' / 's0'
    assert reward_alignment.main(['--run', str(run), '--episodes', '2', '--noise', '0.2',
                                  '--out', str(tmp_path), '--json']) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report['updates'] == 21 and 'finetuned actor mode' in report['behaviours']
    assert 'action_std' not in report['behaviours']['pi_BC mode']['bc_fit']  # no single std
