"""`csil-ros train-expert` end to end at a tiny budget: record, curve, checkpoint and resume."""

import csv
import json

import pytest
from sim_bridge.expert_training import main, sac_config
import torch


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _train(tmp_path, env_steps, *extra):
    return main(['--task', 'hopper', '--env-steps', str(env_steps), '--eval-every', '10025',
                 '--eval-episodes', '20', '--checkpoint-every', '10025', '--threads', '1',
                 '--out-dir', str(tmp_path / 'out'), '--work-dir', str(tmp_path / 'work'),
                 '--no-progress', *extra])


def test_sac_expert_config_trains_every_twin_head():
    config = sac_config(seed=0, threads=1)
    assert config.method == 'sac' and config.critic.num_critics == 2
    assert config.critic.per_head_bellman


def test_train_record_and_resume(tmp_path, capsys):
    warmup = sac_config(0, 1).replay.min_online_transitions
    assert _train(tmp_path, warmup + 50) == 0  # random warm-up, then 51 updates
    out = tmp_path / 'out'
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert record == json.loads((out / 'hopper.json').read_text())
    assert record['env_steps'] == warmup + 50 and record['updates'] == 51
    assert record['exported'] == 'last' and record['exported_policy_env_steps'] == warmup + 50
    assert len(record['expert_returns']) == record['eval_episodes'] == 20
    assert (out / 'hopper.safetensors').stat().st_size > 0
    with open(out / 'hopper_training.csv') as handle:
        (row,) = list(csv.DictReader(handle))
    assert int(row['env_steps']) == 10025 and float(row['temperature']) > 0
    assert _train(tmp_path, warmup + 60) == 0
    assert f'resumed hopper at step {warmup + 50}' in capsys.readouterr().out
    assert json.loads((out / 'hopper.json').read_text())['updates'] == 61
    last_policy = (out / 'hopper.safetensors').read_bytes()
    # The best evaluation (the only one, at 10025 steps) survived the checkpoint and resume.
    assert _train(tmp_path, warmup + 60, '--export', 'best') == 0
    best = json.loads((out / 'hopper.json').read_text())
    assert best['exported'] == 'best' and best['exported_policy_env_steps'] == 10025
    assert best['env_steps'] == warmup + 60
    assert (out / 'hopper.safetensors').read_bytes() != last_policy
