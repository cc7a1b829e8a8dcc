"""The single-process reference loop end to end on the push task, at a tiny budget."""

import csv
import json

from csil_ros.bench.sample_efficiency import finished
from csil_ros.core.config import POLICY_KINDS, PolicyConfig
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_from_bytes
from csil_ros.reference.loop import load_config, main, ReferenceRun
from csil_ros.reference.results import PretrainLog
from csil_ros.reference.rollouts import collect_demonstrations
import numpy as np
import pytest
from sim_bridge.tasks import expert_generator, make_expert, make_task, reach
import torch

TINY = [
    '--task', 'push', '--demo-episodes', '2', '--env-steps', '300', '--eval-every', '150',
    '--eval-episodes', '2', '--threads', '1', '--no-progress']


def _config(tmp_path, method='csil'):
    path = tmp_path / f'{method}.yaml'
    path.write_text(
        f'method: {method}\n'
        'checkpoint_every: 150\n'
        'learner:\n'
        '  policy: {hidden_sizes: [32, 32], num_features: 32}\n'
        '  critic: {hidden_size: 32}\n'
        '  bc: {steps: 30, batch_size: 32}\n'
        '  critic_pretrain: {steps: 10, batch_size: 32}\n'
        '  replay: {min_online_transitions: 100, online_batch_size: 32, demo_batch_size: 32}\n')
    return str(path)


@pytest.mark.parametrize('method', ['csil', 'sqil'])
def test_run_folder_holds_metrics_curve_policy_and_demos(tmp_path, method, capsys):
    run_dir = tmp_path / 'run'
    assert main(['--config', _config(tmp_path, method), '--run-dir', str(run_dir)] + TINY) == 0
    summary = json.loads((run_dir / 'metrics.json').read_text())
    assert summary['env_steps'] == 300 and summary['updates'] == 201
    assert summary['success_task'] and 0.0 <= summary['bc']['success_rate'] <= 1.0
    # What the numbers depend on besides seed and settings: float32 variance by default.
    assert summary['numerics']['hetstat_variance'] == 'float32'
    assert summary['numerics']['torch'] == torch.__version__
    assert summary['numerics']['device'] == 'cpu' and 'cpu' in summary['numerics']
    with open(run_dir / 'metrics.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r['env_steps']) for r in rows] == [150, 300]
    assert (run_dir / 'learning_curve.png').read_bytes()[:4] == b'\x89PNG'
    _, info = policy_from_bytes((run_dir / 'policy.safetensors').read_bytes())
    assert info.obs_dim == 16 and info.action_dim == 3
    assert DemonstrationSet.load(run_dir / 'demos.safetensors').num_episodes == 2
    with open(run_dir / 'pretrain.csv') as handle:
        phases = {row['phase'] for row in csv.DictReader(handle)}
    assert phases == ({'bc', 'critic_pretrain'} if method == 'csil' else {'bc'})
    assert 'BC:' in capsys.readouterr().out
    # The harness's aggregation (`bench sample-efficiency --no-run`) takes the folder as it is.
    assert finished(run_dir, summary['config']['learner']['policy']['kind'])


def test_pretrain_log_keeps_the_bc_loss_of_every_policy_kind(tmp_path):
    log = PretrainLog(tmp_path / 'pretrain.csv')
    obs, action = torch.randn(8, 4), torch.rand(8, 2) * 1.8 - 0.9
    for step, kind in enumerate(POLICY_KINDS):
        _, metrics = build_policy(4, 2, PolicyConfig(kind=kind)).bc_loss(obs, action)
        log.writer('bc')(step, {name: float(value) for name, value in metrics.items()})
    log.close()
    with open(tmp_path / 'pretrain.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(POLICY_KINDS)
    for kind, row in zip(POLICY_KINDS, rows):
        losses = [row[name] for name in ('bc_mse', 'bc_nll', 'bc_flow_matching') if row[name]]
        assert losses, f'{kind}: no BC loss in pretrain.csv'


def test_rerun_resumes_instead_of_starting_over(tmp_path, capsys):
    run_dir, config = tmp_path / 'run', _config(tmp_path)
    assert main(['--config', config, '--run-dir', str(run_dir)] + TINY) == 0
    first = json.loads((run_dir / 'metrics.json').read_text())
    capsys.readouterr()
    longer = [a if a != '300' else '450' for a in TINY]
    assert main(['--config', config, '--run-dir', str(run_dir)] + longer) == 0
    assert 'resumed' in capsys.readouterr().out
    second = json.loads((run_dir / 'metrics.json').read_text())
    assert second['env_steps'] == 450 and second['updates'] == first['updates'] + 150
    assert second['evaluations'][:2] == first['evaluations']


def test_a_resumed_run_that_stops_early_is_not_finished(tmp_path, monkeypatch, capsys):
    run_dir, config = tmp_path / 'run', _config(tmp_path)
    assert main(['--config', config, '--run-dir', str(run_dir)] + TINY) == 0
    assert finished(run_dir, 'hetstat')

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(ReferenceRun, 'train', interrupted)
    longer = [a if a != '300' else '450' for a in TINY]
    with pytest.raises(KeyboardInterrupt):
        main(['--config', config, '--run-dir', str(run_dir)] + longer)
    # Its metrics.json is still the 300-step run's, which the harness must not take for 450.
    assert not finished(run_dir, 'hetstat')


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / 'bad.yaml'
    path.write_text('learner:\n  bc: {stepz: 3}\n')
    assert main(['--config', str(path)]) == 2
    assert 'unknown keys in learner.bc' in capsys.readouterr().err


def test_exploration_scale_multiplies_the_pre_tanh_spread_of_online_actions(tmp_path):
    config = load_config(_config(tmp_path), {'task': 'push', 'demo_episodes': 2, 'threads': 1})
    run = ReferenceRun(config, tmp_path, progress=False)
    obs = run.env.reset(seed=0)[0]
    with torch.no_grad():
        dist = run.learner.policy(torch.as_tensor(obs))
    spreads = {}
    for scale in (1.0, 2.0):
        run.config.exploration_scale = scale
        pre_tanh = np.arctanh(np.stack([run._explore(obs) for _ in range(400)]))
        spreads[scale] = (pre_tanh - dist.loc.numpy()).std(0) / dist.scale.numpy()
    assert np.allclose(spreads[1.0], 1.0, atol=0.15)
    assert np.allclose(spreads[2.0], 2.0, atol=0.3)


def test_exploration_scale_of_a_policy_without_one_std_is_refused(tmp_path):
    path = tmp_path / 'flow.yaml'
    path.write_text('exploration_scale: 3.0\nlearner:\n  policy: {kind: flow}\n')
    with pytest.raises(ValueError, match='a flow policy has no single std'):
        load_config(str(path), {})
    path.write_text('exploration_scale: 3.0\nlearner:\n  policy: {kind: mlp}\n')
    assert load_config(str(path), {}).exploration_scale == 3.0


def test_online_transitions_carry_the_task_reward_that_sac_learns_from(tmp_path):
    config = load_config(_config(tmp_path, 'sac'), {'task': 'push', 'demo_episodes': 2,
                                                    'threads': 1, 'env_steps': 40})
    run = ReferenceRun(config, tmp_path, progress=False)
    run.pretrain()
    run.train()
    stored = run.learner.online_replay.sample(32, torch.Generator().manual_seed(0)).reward
    # Push's shaped reward is negative distance terms, never exactly 0 (0.0 was stored before).
    assert stored.abs().min() > 0


def test_demonstrations_draw_the_expert_from_its_own_stream_not_the_tasks():
    # An expert reset with default_rng(seed) would take its per-episode speed from the number
    # that set the start shoulder angle (README, "`reach_mid`"): here it must not.
    env = make_task('reach_mid')
    expert = make_expert('reach_mid', env)
    speeds, shoulders = [], []
    for seed in range(40):
        demos, _ = collect_demonstrations(env, expert, 1, seed, 'reach_mid')
        speeds.append(expert._speed)
        shoulders.append(demos.observation[0, reach.OBS_JOINT_POS][0])
        expert.reset(expert_generator(seed))
        assert expert._speed == speeds[-1]
    assert abs(np.corrcoef(speeds, shoulders)[0, 1]) < 0.4
    correlated = []
    for seed in range(40):
        expert.reset(np.random.default_rng(seed))
        correlated.append(expert._speed)
    assert np.corrcoef(correlated, shoulders)[0, 1] > 0.99
