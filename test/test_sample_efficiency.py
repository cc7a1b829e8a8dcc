"""
The sample-efficiency harness: a tiny grid in the reference transport, resumed without rerunning.

Learning quality is not checked here (that is what the harness measures); the checks are that a
grid runs, that finished cells are skipped on a second invocation, that the aggregate holds
quartiles consistent with the per-run metrics, and that policy kinds are kept apart (results
keyed by method and kind, resumed from folders made here without training), and that a run
whose learner diverges is recorded and skipped in both transports.
"""

import contextlib
import io
import json
import shutil

from csil_ros.bench.sample_efficiency import (cell_summary, grid_runs, main, run_label,
                                              wall_per_100k_env_steps)
from csil_ros.bench.sample_efficiency_runs import parse_override, reference_config
from csil_ros.core.config import PolicyConfig
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_to_bytes
from domains import domain_id
import numpy as np
import pytest
from tiny_runs import TINY_PUSH_RUN

TINY = TINY_PUSH_RUN + ['--set', 'policy.eval_every_steps=200']


def test_cell_summary_quartiles():
    """Median, quartiles and the highest 25th percentile over seeds, step by step."""
    curves = {0: [(0, 0.2), (100, 0.5)], 1: [(0, 0.4), (100, 0.7)], 2: [(0, 0.3), (100, 0.9)]}
    cell = cell_summary(curves)
    assert cell['env_steps'] == [0, 100]
    assert cell['median'] == [0.3, 0.7]
    assert cell['bc_median'] == 0.3
    assert cell['final_q25'] == pytest.approx(np.percentile([0.5, 0.7, 0.9], 25))
    assert cell['highest_q25'] == pytest.approx(np.percentile([0.5, 0.7, 0.9], 25))


def test_wall_per_100k_steps_counts_only_the_finetuning():
    rows = [{'env_steps': 0, 'eval_success_rate': 0.3},  # BC's level: no wall, no updates
            {'env_steps': 2000, 'updates': 1, 'wall_s': 10.0},
            {'env_steps': 4000, 'updates': 2001, 'wall_s': 210.0},
            {'env_steps': 6000, 'updates': 4001, 'wall_s': 410.0}]
    assert wall_per_100k_env_steps(rows) == pytest.approx(1e4)  # 400 s per 4000 steps
    assert wall_per_100k_env_steps(rows[:2]) is None


def test_override_parsing():
    """section.dotted.name=yaml-value; anything else is refused."""
    assert parse_override('learner.bc.steps=50') == ('learner', 'bc.steps', 50)
    assert parse_override('replay.bags=[a, b]') == ('replay', 'bags', ['a', 'b'])
    with pytest.raises(Exception):
        parse_override('learner=5')


def _tiny_args(results, *seeds):
    return ['--tasks', 'push', '--transport', 'reference', '--methods', 'csil', '--seeds', *seeds,
            '--env-steps', '400', '--results', str(results), '--json'] + TINY


@pytest.fixture(scope='module')
def tiny_grid(tmp_path_factory):
    """Return (results folder, output) of two seeds of CSIL on push, run once for the module."""
    results = tmp_path_factory.mktemp('tiny_grid')
    output = io.StringIO()
    with contextlib.redirect_stdout(output):
        assert main(_tiny_args(results, '0', '1')) == 0
    return results, output.getvalue()


def _copy_of(tiny_grid, destination):
    """Copy the module's grid into a test's own folder (tests write into theirs)."""
    shutil.copytree(tiny_grid[0], destination, dirs_exist_ok=True)


def test_tiny_grid_runs_and_resumes(tiny_grid, tmp_path, capsys):
    """Two seeds of CSIL on push; the second invocation reruns nothing."""
    _copy_of(tiny_grid, tmp_path)
    first = tiny_grid[1]
    assert first.count('running push d10 csil') == 2
    aggregate = json.loads(first.strip().splitlines()[-1])
    (cell,) = aggregate['cells']
    assert cell['env_steps'] == [0, 200, 400] and cell['seeds'] == [0, 1]
    assert cell['resumed_seeds'] == []  # both ran uninterrupted
    finals = [json.loads((tmp_path / 'push' / 'd10' / 'csil' / f's{s}' / 'metrics.json')
                         .read_text())['evaluations'][-1]['eval_success_rate'] for s in (0, 1)]
    assert cell['final_median'] == pytest.approx(np.median(finals))
    walls = []
    for seed in (0, 1):
        rows = json.loads((tmp_path / 'push' / 'd10' / 'csil' / f's{seed}' / 'metrics.json')
                          .read_text())['evaluations']  # at 200 (1 update) and 400 (201)
        walls.append(1e5 / 200 * (rows[-1]['wall_s'] - rows[0]['wall_s']))
    assert cell['wall_s_per_100k_env_steps'] == pytest.approx(np.median(walls)) and walls[0] > 0
    assert (tmp_path / 'push_d10.png').stat().st_size > 10_000
    assert not (tmp_path / 'push_by_demos.png').exists()  # one demonstration count
    made_with, _, header, _, row = (tmp_path / 'results.md').read_text().splitlines()
    assert made_with == 'Made with ' + ' '.join(  # sorted, as settings.json records them
        f'--set {o}' for o in sorted(TINY[1::2]))
    assert header.startswith('| task | demos | method | seeds | BC | final median (IQR)')
    assert row.startswith(f'| push | 10 | csil | 2 | {cell["bc_median"]:.2f} | '
                          f'{cell["final_median"]:.2f} (')
    assert main(_tiny_args(tmp_path, '0', '1')) == 0
    assert 'running' not in capsys.readouterr().out


def test_reference_transport_applies_every_learner_override_it_reads_and_refuses_the_rest(
        tmp_path, capsys):
    """A --set the reference loop would not apply is refused before anything runs."""
    overrides = [('learner', 'variance_precision', 'bfloat16'),
                 ('learner', 'replay.online_batch_size', 64),
                 ('learner', 'min_online_transitions', 300)]
    learner = reference_config('push', 'csil', 10, 0, 400, tmp_path / 'run', overrides).learner
    assert learner.variance_precision == 'bfloat16'
    assert (learner.replay.online_batch_size, learner.replay.min_online_transitions) == (64, 300)
    assert learner.replay.demo_batch_size == 256  # the experiment file's, kept beside them
    for ignored in ('learner.updates_per_transition=2', 'learner.seed=3'):
        args = ['--tasks', 'push', '--transport', 'reference', '--methods', 'csil', '--seeds', '0',
                '--results', str(tmp_path / 'results'), '--set', ignored]
        assert main(args) == 2
        err = capsys.readouterr().err
        assert f'--set {ignored.split("=")[0]}: the reference loop does not read it' in err
        assert '--transport ros' in err
        assert not (tmp_path / 'results').exists()


def test_a_folder_keeps_the_overrides_of_its_runs_and_refuses_others(tmp_path, capsys):
    """Results made with --set are never mixed with, or read as, another setting's."""
    _finished_run(tmp_path / 'push' / 'd10' / 'csil' / 's0', 'hetstat', (0.5, 0.4))
    args = ['--tasks', 'push', '--transport', 'reference', '--methods', 'csil', '--seeds', '0',
            '--results', str(tmp_path), '--json']
    variant = ['--set', 'learner.finetune.beta=0.1', '--set', 'learner.critic.num_critics=2',
               '--set', f'experiment.domain_id={domain_id("sample_efficiency")}']
    assert main(args + variant) == 0
    recorded = ['learner.critic.num_critics=2', 'learner.finetune.beta=0.1']  # not experiment.*
    assert json.loads((tmp_path / 'settings.json').read_text())['overrides'] == recorded
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])['overrides'] == recorded
    assert main(args) == 2  # the defaults asked of the variant's folder
    assert 'holds runs made with --set' in capsys.readouterr().err
    assert main(args + ['--no-run']) == 0  # reading it is fine, and names the variant
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])['overrides'] == recorded
    assert (tmp_path / 'results.md').read_text().startswith(
        'Made with --set learner.critic.num_critics=2 --set learner.finetune.beta=0.1\n')


def test_no_run_aggregates_unfinished_runs_from_their_progress(tiny_grid, tmp_path, capsys):
    """--no-run reads an unfinished run's progress.json, lists its seed, and runs nothing."""
    _copy_of(tiny_grid, tmp_path)
    shutil.rmtree(tmp_path / 'push' / 'd10' / 'csil' / 's1')
    run_dir = tmp_path / 'push' / 'd10' / 'csil' / 's0'
    progress = json.loads((run_dir / 'progress.json').read_text())
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    assert progress['evaluations'] == metrics['evaluations'] and progress['bc'] == metrics['bc']
    assert progress['env_steps_budget'] == 400
    (run_dir / 'summary.json').unlink()  # as a run stopped before its budget leaves it
    # As the loop records a resume at step 170 (test_stop_request.py makes one for real).
    progress['resumed_at_steps'] = [170]
    (run_dir / 'progress.json').write_text(json.dumps(progress))
    capsys.readouterr()
    assert main(_tiny_args(tmp_path, '0', '1') + ['--no-run']) == 0
    out = capsys.readouterr().out
    assert 'running' not in out and 'seeds [0] unfinished' in out
    (cell,) = json.loads(out.strip().splitlines()[-1])['cells']
    assert cell['seeds'] == [0] and cell['unfinished_seeds'] == [0]  # seed 1: no folder
    assert cell['resumed_seeds'] == [{'seed': 0, 'at_steps': [170]}]
    assert cell['env_steps'] == [0, 200, 400]
    assert cell['final_median'] == metrics['evaluations'][-1]['eval_success_rate']
    assert '| push | 10 | csil | 1 (1 unfinished, 1 resumed) |' in (
        tmp_path / 'results.md').read_text()


def test_runs_are_keyed_by_method_and_actual_policy_kind():
    """One label per (method, kind the learner trains); the method alone for its own kind."""
    assert run_label('csil', 'hetstat') == 'csil' and run_label('csil_mlp', 'mlp') == 'csil_mlp'
    assert run_label('csil', 'flow') == 'csil-flow'
    runs = grid_runs(['csil', 'csil_mlp', 'sqil'], ['hetstat', 'flow'], {})
    assert runs == [('csil', 'csil', 'hetstat'), ('csil-flow', 'csil', 'flow'),
                    ('csil_mlp', 'csil_mlp', 'mlp'),  # csil_mlp forces the MLP policy: once
                    ('sqil', 'sqil', 'hetstat'), ('sqil-flow', 'sqil', 'flow')]
    # Without --policy-kinds the experiment file's kind (or --set learner.policy.kind) counts.
    learner = {'policy': {'kind': 'flow_matching', 'hidden_sizes': [256, 256]}}
    assert grid_runs(['csil'], None, learner) == [
        ('csil-flow_matching', 'csil', 'flow_matching')]
    assert grid_runs(['csil'], None, {}) == [('csil', 'csil', 'hetstat')]


def _finished_run(run_dir, kind, success):
    """Write what a finished run leaves that the harness reads: summary, metrics, policy."""
    run_dir.mkdir(parents=True)
    (run_dir / 'summary.json').write_text(json.dumps({'complete': True}))
    rows = [{'env_steps': steps, 'eval_success_rate': value, 'eval_return_mean': 0.0}
            for steps, value in ((0, success[0]), (200, success[1]))]
    (run_dir / 'metrics.json').write_text(json.dumps({'evaluations': rows}))
    config = PolicyConfig(kind=kind, hidden_sizes=(8,), bottleneck=4, num_features=8,
                          flow_layers=1)
    (run_dir / 'policy.safetensors').write_bytes(
        policy_to_bytes(build_policy(16, 3, config), 3, 200))


def test_kinds_are_resumed_apart_and_a_wrong_kind_is_refused(tmp_path, capsys):
    """Finished folders per kind are read, not rerun; a folder of another kind is an error."""
    _finished_run(tmp_path / 'push' / 'd10' / 'csil' / 's0', 'hetstat', (0.5, 0.4))
    _finished_run(tmp_path / 'push' / 'd10' / 'csil-flow' / 's0', 'flow', (0.3, 0.6))
    args = ['--tasks', 'push', '--transport', 'reference', '--methods', 'csil', '--seeds', '0',
            '--results', str(tmp_path), '--json']
    assert main(args + ['--policy-kinds', 'hetstat', 'flow']) == 0
    out = capsys.readouterr().out
    assert 'running' not in out
    cells = {c['label']: c for c in json.loads(out.strip().splitlines()[-1])['cells']}
    assert sorted(cells) == ['csil', 'csil-flow']
    assert cells['csil']['policy_kind'] == 'hetstat' and cells['csil']['median'] == [0.5, 0.4]
    assert cells['csil-flow']['policy_kind'] == 'flow'
    assert cells['csil-flow']['median'] == [0.3, 0.6]
    # The experiment file's kind by override reaches the same folder.
    assert main(args + ['--set', 'learner.policy.kind=flow']) == 0
    (cell,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])['cells']
    assert cell['label'] == 'csil-flow' and cell['median'] == [0.3, 0.6]
    _finished_run(tmp_path / 'push' / 'd10' / 'csil-flow_mlp' / 's0', 'hetstat', (0.1, 0.1))
    with pytest.raises(ValueError, match="policy kind 'hetstat', not 'flow_mlp'"):
        main(args + ['--policy-kinds', 'flow_mlp'])


def test_a_diverging_run_is_recorded_and_the_grid_goes_on(tmp_path, capsys):
    """A reward learning rate of 1000 makes the refined reward model blow up within updates."""
    args = ['--tasks', 'push', '--transport', 'reference', '--methods', 'csil_mlp',
            'csil_no_refine', '--seeds', '0', '--env-steps', '400', '--results', str(tmp_path),
            '--json',
            '--set', 'learner.finetune.reward_learning_rate=1000'] + TINY
    assert main(args) == 0
    out = capsys.readouterr().out
    aggregate = json.loads(out.strip().splitlines()[-1])
    assert [cell['label'] for cell in aggregate['cells']] == ['csil_no_refine']  # no refinement
    (diverged,) = aggregate['diverged']
    assert (diverged['label'], diverged['seed']) == ('csil_mlp', 0)
    assert 'non-finite loss' in diverged['error'] and 'diverged' in out
    assert (tmp_path / 'push' / 'd10' / 'csil_mlp' / 's0' / 'diverged.json').is_file()
    assert 'Runs that diverged' in (tmp_path / 'results.md').read_text()
    assert main(args) == 0  # not rerun, still reported
    out = capsys.readouterr().out
    assert 'running' not in out
    assert json.loads(out.strip().splitlines()[-1])['diverged'] == [diverged]


def test_a_diverging_learner_node_is_recorded_as_in_the_reference_loop(tmp_path, capsys):
    """
    Through the node suite: the learner node exits 1, the harness reads its diverged.json.

    The reward learning rate is an int here, as YAML reads it: the harness makes it the float
    the node's DOUBLE parameter needs (a reward learning rate of 1 diverges within 10 updates).
    """
    domain = domain_id('sample_efficiency')
    args = ['--tasks', 'push', '--transport', 'ros', '--methods', 'csil_mlp', '--seeds', '0',
            '--env-steps', '400', '--results', str(tmp_path), '--json',
            '--set', f'experiment.domain_id={domain}',
            '--set', 'learner.finetune.reward_learning_rate=1'] + TINY  # the node's maximum
    assert main(args) == 0
    out = capsys.readouterr().out
    aggregate = json.loads(out.strip().splitlines()[-1])
    assert aggregate['transport'] == 'ros' and aggregate['cells'] == []
    (diverged,) = aggregate['diverged']
    assert (diverged['label'], diverged['seed']) == ('csil_mlp', 0)
    assert 'non-finite loss' in diverged['error'], diverged
    run_dir = tmp_path / 'push' / 'd10' / 'csil_mlp' / 's0'
    assert (run_dir / 'diverged.json').is_file()
    assert json.loads((run_dir / 'learner' / 'diverged.json').read_text()) == {
        'error': diverged['error']}
    summary = json.loads((run_dir / 'summary.json').read_text())
    assert summary['exit_codes']['learner']['code'] == 1
    assert main(args) == 0  # not rerun
    assert 'running' not in capsys.readouterr().out


def test_no_run_plots_final_scores_by_demonstration_count(tiny_grid, tmp_path, capsys):
    """A task with runs at two demonstration counts gets one figure over them, and two cells."""
    _copy_of(tiny_grid, tmp_path)
    shutil.copytree(tmp_path / 'push' / 'd10', tmp_path / 'push' / 'd1')  # as if run with 1
    assert main(_tiny_args(tmp_path, '0', '1') + ['--demos', '1', '10', '--no-run']) == 0
    cells = json.loads(capsys.readouterr().out.strip().splitlines()[-1])['cells']
    assert [cell['demos'] for cell in cells] == [1, 10]
    assert (tmp_path / 'push_by_demos.png').stat().st_size > 10_000


def _aggregate_of(tiny_grid, folder, seed, capsys):
    """Return the aggregate.json path of a copy of the module's grid that keeps one seed."""
    _copy_of(tiny_grid, folder)
    shutil.rmtree(folder / 'push' / 'd10' / 'csil' / f's{1 - seed}')
    assert main(_tiny_args(folder, str(seed)) + ['--no-run']) == 0
    capsys.readouterr()
    return folder / 'aggregate.json'


def _cell_of(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])['cells'][0]


def test_merge_summarises_a_cell_over_the_seeds_of_two_batches(tiny_grid, tmp_path, capsys):
    """Seed 0 here and seed 1 from another batch's aggregate give the two-seed grid's cell."""
    whole = json.loads((tiny_grid[0] / 'aggregate.json').read_text())['cells'][0]
    earlier = _aggregate_of(tiny_grid, tmp_path / 'earlier', 1, capsys)
    here = tmp_path / 'here'
    _aggregate_of(tiny_grid, here, 0, capsys)
    assert main(_tiny_args(here, '0') + ['--no-run', '--merge', str(earlier)]) == 0
    cell = _cell_of(capsys)
    assert cell['seeds'] == [0, 1] and cell['merged_seeds'] == [1]
    for key in ('env_steps', 'median', 'q25', 'q75', 'final_median', 'highest_q25'):
        assert cell[key] == whole[key], key
    assert cell['per_seed']['1']['source'] == str(earlier)
    # An aggregate from before per-seed scores were kept still gives its one-seed cells.
    old = json.loads(earlier.read_text())
    del old['cells'][0]['per_seed']
    earlier.write_text(json.dumps(old))
    assert main(_tiny_args(here, '0') + ['--no-run', '--merge', str(earlier)]) == 0
    assert _cell_of(capsys)['median'] == whole['median']


def test_merge_refuses_what_it_cannot_split_or_tell_apart(tiny_grid, tmp_path, capsys):
    """A multi-seed cell without per-seed scores, a seed in both, other overrides: exit 2."""
    earlier = _aggregate_of(tiny_grid, tmp_path / 'earlier', 1, capsys)
    here = tmp_path / 'here'
    _copy_of(tiny_grid, here)
    assert main(_tiny_args(here, '0', '1') + ['--no-run', '--merge', str(earlier)]) == 2
    assert 'seeds [1] are both in' in capsys.readouterr().err
    # Asked to run seed 1 (not in this folder) while merging it: refused before running it.
    shutil.rmtree(here / 'push' / 'd10' / 'csil' / 's1')
    assert main(_tiny_args(here, '0', '1') + ['--merge', str(earlier)]) == 2
    assert 'running' not in capsys.readouterr().out
    assert not (here / 'push' / 'd10' / 'csil' / 's1').exists()
    old = json.loads((tiny_grid[0] / 'aggregate.json').read_text())
    del old['cells'][0]['per_seed']
    (tmp_path / 'old.json').write_text(json.dumps(old))
    assert main(_tiny_args(here, '0') + ['--no-run', '--merge', str(tmp_path / 'old.json')]) == 2
    assert 'cannot be merged one by one' in capsys.readouterr().err
    other = json.loads(earlier.read_text())
    other['overrides'] = ['learner.finetune.beta=0.1']
    (tmp_path / 'other.json').write_text(json.dumps(other))
    assert main(_tiny_args(here, '0') + ['--no-run', '--merge', str(tmp_path / 'other.json')]
                ) == 2
    assert 'only runs of one setting can be merged' in capsys.readouterr().err
