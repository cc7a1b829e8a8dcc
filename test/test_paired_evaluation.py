"""`csil-ros bench paired-eval`: its statistics, batched rollouts, and one tiny CSIL run."""

import contextlib
import io
import json

from csil_ros.bench import paired_evaluation, sample_efficiency
from csil_ros.core.data import transitions_from_episodes
from csil_ros.reference.rollouts import run_episode
import numpy as np
import pytest
from sim_bridge.tasks import episode_parameters, make_task, push
from tiny_runs import TINY_PUSH_RUN as TINY
import torch


def test_sign_test_and_bootstrap_interval():
    assert paired_evaluation.sign_test(0, 0) == 1.0
    assert paired_evaluation.sign_test(5, 5) == 1.0
    # 10 wins, 0 losses: 2 * 0.5 ** 10.
    assert paired_evaluation.sign_test(10, 0) == pytest.approx(2 / 1024)
    assert paired_evaluation.sign_test(2, 8) == pytest.approx(2 * 56 / 1024)  # 1 + 10 + 45
    differences = np.r_[np.ones(30), np.zeros(60), -np.ones(10)]
    low, high = paired_evaluation.bootstrap_interval(differences)
    assert low < 0.2 < high and high - low < 0.25
    assert paired_evaluation.bootstrap_interval(differences) == [low, high]  # seeded
    assert paired_evaluation.bootstrap_interval(np.full(50, 0.3)) == pytest.approx([0.3, 0.3])


def test_quartiles_of_the_nearest_demonstration_distance():
    distances = np.arange(8, dtype=float)
    scores = {'pi_BC': np.array([1, 1, 0, 0, 0, 0, 0, 0.0]),
              'finetuned': np.array([1, 1, 1, 1, 0, 0, 0, 1.0])}
    rows = paired_evaluation.by_quartile(distances, scores)
    assert [r['episodes'] for r in rows] == [2, 2, 2, 2]  # the largest lands in the last
    assert [r['pi_BC'] for r in rows] == [1.0, 0.0, 0.0, 0.0]
    assert [r['finetuned'] for r in rows] == [1.0, 1.0, 0.0, 0.5]


def test_distances_are_between_episode_parameters_of_resets():
    env = make_task('push')
    episodes = []
    for seed in (3, 4):
        first, _ = env.reset(seed=seed)
        step, *_ = env.step(np.zeros(3))
        episodes.append({'observations': [first, step], 'actions': [np.zeros(3)],
                         'terminal': False})
    demos = transitions_from_episodes(episodes)
    resets = [env.reset(seed=seed)[0] for seed in (3, 4, 9)]
    distances = paired_evaluation.nearest_demo_distances('push', demos, resets)
    assert distances[:2] == pytest.approx([0.0, 0.0], abs=1e-6)
    nearest = min(np.linalg.norm(resets[2][push.OBS_GOAL_FROM_PUCK]
                                 - r[push.OBS_GOAL_FROM_PUCK]) for r in resets[:2])
    assert distances[2] == pytest.approx(nearest, abs=1e-6)
    assert episode_parameters('hopper', np.zeros(11)) is None
    assert paired_evaluation.nearest_demo_distances('hopper', demos, resets) is None
    with pytest.raises(ValueError, match='unknown task'):
        episode_parameters('pong', np.zeros(3))


class _Elementwise(torch.nn.Module):
    """A policy whose mode has no matrix product, so a batch rounds as single calls do."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, obs):
        mode = torch.tanh(0.7 * obs[..., :self.dim] + 0.2)
        return type('Mode', (), {'mode': lambda _: mode})()


@pytest.mark.parametrize('task, dim', [('push', 3), ('hopper', 3)])
def test_batched_rollouts_end_as_one_at_a_time_rollouts(task, dim):
    """Hopper falls at different steps per seed: the finished envs must stop stepping."""
    policy = _Elementwise(dim)
    seeds = [11, 12, 13]
    batched = paired_evaluation.batched_rollouts(task, policy, seeds)
    env = make_task(task)
    for seed, row in zip(seeds, batched):
        _, stats = run_episode(
            env, lambda o: policy(torch.as_tensor(o)).mode().numpy(), seed)
        assert (row['return'], row['success'], row['length']) == pytest.approx(
            (stats['return'], stats['success'], stats['length']))
    if task == 'hopper':
        assert len({row['length'] for row in batched}) > 1


@pytest.fixture(scope='module')
def tiny_results(tmp_path_factory):
    """Return the results folder of tiny CSIL and SQIL runs on push."""
    results = tmp_path_factory.mktemp('paired_runs')
    with contextlib.redirect_stdout(io.StringIO()):
        assert sample_efficiency.main(
            ['--tasks', 'push', '--methods', 'csil', 'sqil', '--transport', 'reference',
             '--seeds', '0', '--env-steps', '220', '--results', str(results)] + TINY) == 0
    return results


def test_a_tiny_csil_run_is_evaluated_paired_and_by_distance(tiny_results, tmp_path, capsys):
    run = tiny_results / 'push' / 'd10' / 'csil' / 's0'
    args = ['--run', str(run), '--episodes', '8', '--out', str(tmp_path), '--json']
    assert paired_evaluation.main(args) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (report['task'], report['episodes'], report['updates']) == ('push', 8, 21)
    assert report['fixed'] + report['broken'] <= 8
    assert report['difference'] == pytest.approx(
        report['score']['finetuned'] - report['score']['pi_BC'])
    low, high = report['difference_95']
    assert low <= report['difference'] <= high
    assert sum(row['episodes'] for row in report['by_demo_distance']) == 8
    full = json.loads((tmp_path / 'paired_evaluation.json').read_text())
    assert [e['seed'] for e in full['per_episode']] == list(range(1_000_000, 1_000_008))
    assert all(e['nearest_demo_distance'] >= 0.0 for e in full['per_episode'])
    assert (tmp_path / 'paired_evaluation.png').stat().st_size > 10_000
    assert paired_evaluation.main(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == report

    several = tmp_path / 'several'
    assert paired_evaluation.main(['--run', str(run), str(run), '--episodes', '8', '--out',
                                   str(several), '--json']) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary['runs'] == [report, report]
    assert summary['median_difference'] == report['difference']
    assert (several / 'summary.png').stat().st_size > 10_000
    assert len([p for p in several.iterdir() if p.is_dir()]) == 2
    with pytest.raises(SystemExit):  # several runs, one default folder each: refused
        paired_evaluation.main(['--run', str(run), str(run)])


def test_runs_without_pi_bc_are_refused(tiny_results, tmp_path, capsys):
    sqil = tiny_results / 'push' / 'd10' / 'sqil' / 's0'
    assert paired_evaluation.main(['--run', str(sqil), '--out', str(tmp_path)]) == 2
    assert 'without pi_BC' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        paired_evaluation.main(['--run', str(sqil), '--episodes', '2'])
