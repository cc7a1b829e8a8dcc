"""
Every expressive policy class through the ROS node suite, end to end (issue 8).

For each of the flow and flow-matching kinds, stationary and not, one tiny lockstep run of the
experiment runner (every node its own process over real DDS): the learner BC-pretrains that
policy, publishes it, pretrains the critic and finetunes it with CSIL; the policy node parses
each version from the weights topic and hot-swaps it while collecting. Budgets are cut to
seconds (a few dozen pretraining steps on small batches, 300 collected steps, a quarter update
per transition); the checks are about the policy class reaching and working in every node, not
about learning. flow_mlp's reward model refinement runs with finetune.reward_grad_clip: after
so short a BC its MLP latent (like the MLP policy's) reached NaN within a dozen updates in half
the runs without it; the other kinds ran 250 updates without it in every run (offline, 4-6 seeds).
"""

import json
from pathlib import Path
import re
import subprocess
import sys

from csil_ros.core.serialization import policy_info
from csil_ros.experiment.config_files import write_changed
from domains import domain_id
import pytest

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = domain_id('node_suite_policy_kinds')
KINDS = ('flow', 'flow_mlp', 'flow_matching', 'flow_matching_mlp')
CLIPPED = {'flow_mlp': 10.0}  # kind -> finetune.reward_grad_clip
PRETRAIN_STEPS = 30
COLLECTED, EVAL_BLOCKS, EPISODE_STEPS = 300, 2, 100  # push episodes are 100 steps
TINY = {
    'learner': {'bc': {'steps': PRETRAIN_STEPS, 'batch_size': 64},
                'critic_pretrain': {'steps': PRETRAIN_STEPS, 'batch_size': 64},
                'replay': {'online_batch_size': 64, 'demo_batch_size': 64},
                'min_online_transitions': 100, 'updates_per_transition': 0.25,
                'publish_every_updates': 10, 'checkpoint_every_updates': 0},
    'policy': {'max_env_steps': COLLECTED, 'eval_every_steps': COLLECTED, 'eval_episodes': 1},
    'experiment': {'timeout_s': 300.0, 'startup_timeout_s': 200.0},
}
ACTIVE = re.compile(r'weights version (\d+) \(learner step (\d+)\) active')


def _params_file(tmp_path, kind):
    learner = {**TINY['learner'], 'policy': {'kind': kind}}
    if kind in CLIPPED:
        learner['finetune'] = {'reward_grad_clip': CLIPPED[kind]}
    return write_changed(REPO / 'config' / 'experiment_push.yaml', {**TINY, 'learner': learner},
                         tmp_path / 'experiment.yaml')


@pytest.fixture(scope='module', params=KINDS)
def finished_run(request, tmp_path_factory):
    """Run the tiny experiment with one policy kind; return (kind, completed process, folder)."""
    kind = request.param
    tmp = tmp_path_factory.mktemp(kind)
    run_dir = tmp / 'run'
    result = subprocess.run(
        [sys.executable, '-m', 'csil_ros.experiment.cli', '--config',
         str(_params_file(tmp, kind)), '--run-dir', str(run_dir), '--domain-id', str(DOMAIN_ID),
         '--no-progress'], cwd=REPO, capture_output=True, text=True, timeout=400)
    return kind, result, run_dir


def _summary(run_dir):
    return json.loads((run_dir / 'summary.json').read_text())


def test_run_completes_and_every_node_exits_cleanly(finished_run):
    """The runner exits 0; every node exited by itself on SIGINT and none is left."""
    _, result, run_dir = finished_run
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    summary = _summary(run_dir)
    assert summary['complete'] and summary['ended_by'] == 'env_steps'
    assert sorted(summary['exit_codes']) == ['learner', 'policy_0', 'replay', 'sim_bridge_0']
    for name, status in summary['exit_codes'].items():
        assert status == {'code': 0, 'killed': False}, (name, status)
    out = subprocess.run(['ps', '-ewwo', 'args'], capture_output=True, text=True).stdout
    assert [line for line in out.splitlines() if str(run_dir) in line] == []


def test_learner_trains_the_kind_through_every_phase(finished_run):
    """BC, critic pretraining and CSIL updates ran, and the final weights are of that kind."""
    kind, _, run_dir = finished_run
    log = (run_dir / 'logs' / 'learner.log').read_text()
    assert f'BC done ({PRETRAIN_STEPS} steps)' in log, log[-2000:]
    assert f'critic pretraining done ({PRETRAIN_STEPS} steps)' in log, log[-2000:]
    status = _summary(run_dir)['learner_status']
    assert status['method'] == 'csil' and status['phase'] == 'finetune', status
    assert status['updates'] > 0, status
    info = policy_info((run_dir / 'policy.safetensors').read_bytes())
    assert info.config.kind == kind
    # The learner writes its final weights at shutdown, after the runner's last status.
    assert info.version >= status['weights_version'] > 1
    assert info.step >= status['updates']


def test_policy_node_hot_swaps_several_versions(finished_run):
    """The policy node activated increasing versions while collecting and refused none."""
    _, _, run_dir = finished_run
    log = (run_dir / 'logs' / 'policy_0.log').read_text()
    assert 'refused weights' not in log, log[-2000:]
    versions = [int(v) for v, _ in ACTIVE.findall(log)]
    assert versions[0] == 1 and len(versions) >= 3, log[-2000:]
    assert versions == sorted(set(versions))
    rows = json.loads((run_dir / 'metrics.json').read_text())['evaluations']
    assert [row['env_steps'] for row in rows] == [0, COLLECTED], json.dumps(rows)
    assert rows[0]['policy_versions'] == [1]  # BC's level
    assert rows[-1]['policy_version'] > 1 and rows[-1]['updates'] > 0


def test_every_transition_is_stored_once(finished_run):
    """The replay stored every collected and evaluation transition, none twice or missing."""
    _, _, run_dir = finished_run
    summary = _summary(run_dir)
    replay = summary['replay_status']
    assert replay['stored'] == COLLECTED + EVAL_BLOCKS * EPISODE_STEPS
    assert replay['duplicates'] == 0 and replay['gaps'] == 0
    assert summary['lost_transitions'] == {'0': 0}
    assert summary['learner_status']['online_transitions'] >= COLLECTED
