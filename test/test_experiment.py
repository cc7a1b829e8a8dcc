"""
The experiment runner end to end: every node as its own process over real DDS, a tiny budget.

One short run of push's experiment parameter file with budgets cut to seconds (32-wide
networks, 64-row batches, BC and critic pretraining of a few hundred steps, 600 collected steps,
two-episode evaluations); the checks are about plumbing, not learning: weights arrive and their
version increases, every executed transition reaches the replay store exactly once, the run
folder holds what it must, and no process outlives the run. A second run has a node die at
start and checks that the runner says which one and stops the rest.
"""

import json
from pathlib import Path
import subprocess
import sys

from csil_ros.bench import node_run, paired_evaluation
from csil_ros.core.serialization import policy_from_bytes
from csil_ros.experiment.config_files import write_changed
from domains import domain_id
import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = domain_id('experiment')
TINY = {
    'learner': {'policy': {'hidden_sizes': [32, 32], 'num_features': 32},
                'critic': {'hidden_size': 32},
                'bc': {'steps': 300, 'batch_size': 64},
                'critic_pretrain': {'steps': 200, 'batch_size': 64},
                'replay': {'online_batch_size': 64, 'demo_batch_size': 64},
                'min_online_transitions': 200, 'publish_every_updates': 50,
                'checkpoint_every_updates': 200},
    'policy': {'max_env_steps': 600, 'eval_every_steps': 300, 'eval_episodes': 2},
    'experiment': {'timeout_s': 400.0, 'startup_timeout_s': 200.0},
}


def _params_file(tmp_path, changes):
    return write_changed(REPO / 'config' / 'experiment_push.yaml', changes,
                         tmp_path / 'experiment.yaml')


def _run(params, run_dir, timeout=480):
    return subprocess.run(
        [sys.executable, '-m', 'csil_ros.experiment.cli', '--config', str(params),
         '--run-dir', str(run_dir), '--domain-id', str(DOMAIN_ID), '--no-progress'],
        cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _leftovers(run_dir):
    """Return the command lines of processes still running with this run's parameter file."""
    # -ww: without it ps cuts lines at 80 columns when not on a terminal (as under pytest),
    # before the run folder's name.
    out = subprocess.run(['ps', '-ewwo', 'args'], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if str(run_dir) in line]


@pytest.fixture(scope='module')
def finished_run(tmp_path_factory):
    """Run the tiny experiment once; return (completed process, run folder)."""
    tmp = tmp_path_factory.mktemp('experiment')
    run_dir = tmp / 'run'
    result = _run(_params_file(tmp, TINY), run_dir)
    return result, run_dir


def test_run_completes_and_prints_bc_and_final(finished_run):
    """The runner exits 0 and prints BC's and the finetuned policy's evaluation success."""
    result, _ = finished_run
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert 'BC policy: evaluation success' in result.stdout
    assert 'after 600 environment steps' in result.stdout


def test_run_folder_holds_what_it_must(finished_run):
    """Config used, metrics CSV/JSON, curve, final weights, TensorBoard events, node logs."""
    _, run_dir = finished_run
    for name in ('config.yaml', 'metrics.csv', 'metrics.json', 'learning_curve.png',
                 'policy.safetensors', 'summary.json'):
        assert (run_dir / name).is_file(), name
    assert list((run_dir / 'learner' / 'tensorboard').rglob('events.out.tfevents.*'))
    logs = sorted(p.name for p in (run_dir / 'logs').iterdir())
    assert logs == ['learner.log', 'policy_0.log', 'replay.log', 'sim_bridge_0.log']
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    steps = [row['env_steps'] for row in metrics['evaluations']]
    assert steps == [0, 300, 600]
    assert all(row['episodes'] == 2 for row in metrics['evaluations'])


def test_weights_arrive_and_versions_increase(finished_run):
    """BC is version 1 at the first evaluation; later evaluations use newer weights."""
    _, run_dir = finished_run
    rows = json.loads((run_dir / 'metrics.json').read_text())['evaluations']
    assert rows[0]['policy_versions'] == [1]
    assert rows[-1]['policy_version'] > 1
    assert rows[-1]['updates'] > 0


def test_every_transition_reaches_the_replay_once(finished_run):
    """The replay stored exactly the transitions the policy node executed, none twice."""
    _, run_dir = finished_run
    summary = json.loads((run_dir / 'summary.json').read_text())
    replay = summary['replay_status']
    # 600 collected + 3 evaluation blocks of 2 episodes x 100 steps.
    assert replay['stored'] == 600 + 3 * 2 * 100
    assert replay['duplicates'] == 0 and replay['gaps'] == 0
    assert summary['learner_status']['online_transitions'] >= 600


def test_all_processes_exit_cleanly(finished_run):
    """Every node exited by itself on SIGINT (code 0, not killed) and none is left."""
    _, run_dir = finished_run
    summary = json.loads((run_dir / 'summary.json').read_text())
    assert summary['exit_codes'], summary
    for name, status in summary['exit_codes'].items():
        assert status == {'code': 0, 'killed': False}, (name, status)
    assert _leftovers(run_dir) == []


def test_paired_eval_rebuilds_the_finished_run(finished_run):
    """`bench paired-eval` takes a node-suite run: the learner from its parameters and bag."""
    _, run_dir = finished_run
    run = node_run.restored_node_run(run_dir)
    assert (run.config.task, run.config.method, run.demos.num_episodes) == ('push', 'csil', 10)
    assert run.success_task
    published, _ = policy_from_bytes((run_dir / 'policy.safetensors').read_bytes())
    obs = torch.as_tensor(np.asarray(run.demos.observation[:16], dtype=np.float32))
    with torch.no_grad():  # the checkpoint's actor is the final published policy, not pi_BC
        assert torch.equal(run.learner.nets.actor(obs).mode(), published(obs).mode())
        assert not torch.equal(run.learner.nets.reference(obs).mode(), published(obs).mode())
    report = paired_evaluation.measure(run_dir, 4)
    assert report['updates'] == run.learner.counters['updates'] > 0
    assert report['episodes'] == 4 and len(report['by_demo_distance']) == 4
    with pytest.raises(ValueError, match='not a node-suite run'):
        node_run.restored_node_run(run_dir / 'logs')


def test_a_dying_node_is_named_and_the_rest_stop(tmp_path):
    """A bridge that cannot start (a bad mode) ends the run with its name and log tail."""
    params = _params_file(tmp_path, {**TINY, 'sim_bridge': {'mode': 'no_such_mode'}})
    run_dir = tmp_path / 'run'
    result = _run(params, run_dir, timeout=120)
    assert result.returncode != 0
    assert 'sim_bridge_0 exited' in result.stderr, result.stderr[-2000:]
    assert 'mode must be one of' in result.stderr
    assert (run_dir / 'summary.json').is_file()
    assert _leftovers(run_dir) == []
