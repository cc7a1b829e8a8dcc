"""
SIGTERM/SIGINT stop long training loops at a step with a checkpoint, and the rerun resumes.

The signal is sent by the process to itself from inside a learner update, so the step it
arrives in is exact (a timer would race the loop's start-up, before the handlers exist).
"""

import csv
import json
import os
import signal

from csil_ros.core import bc, updates
from csil_ros.core.learning import Learner
from csil_ros.core.stop_request import RunStopped, StopRequest
from csil_ros.reference import loop
import pytest
from sim_bridge import expert_training
from test_reference_loop import _config, TINY


def signal_in_call(monkeypatch, owner, name: str, number: int, signum=signal.SIGTERM):
    """Make owner.name (a module's function or a class's method) send signum at call `number`."""
    function, count = getattr(owner, name), []

    def counted(*args, **kwargs):
        count.append(1)
        if len(count) == number:
            os.kill(os.getpid(), signum)
        return function(*args, **kwargs)
    monkeypatch.setattr(owner, name, counted)


def signal_at_update(monkeypatch, number: int, signum=signal.SIGTERM):
    """Make the learner send signum to this process during its update `number` (1-based)."""
    signal_in_call(monkeypatch, Learner, 'update', number, signum)


def test_first_signal_sets_the_flag_and_the_second_acts_as_before():
    # Python's own ^C handler first: earlier in-process tests (the learner node's main) leave
    # theirs installed.
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    term = signal.getsignal(signal.SIGTERM)
    try:
        with StopRequest() as stop:
            assert not stop
            os.kill(os.getpid(), signal.SIGINT)
            assert stop and stop.signum == signal.SIGINT
            assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
            with pytest.raises(KeyboardInterrupt):  # a second ^C interrupts
                os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGTERM) is term
    finally:
        signal.signal(signal.SIGINT, outer)
    assert RunStopped(signal.SIGTERM, 5, 10, 'x').exit_code == 143


def test_reference_loop_stops_with_a_checkpoint_and_resumes(tmp_path, monkeypatch, capsys):
    run_dir, config = tmp_path / 'run', _config(tmp_path)
    args = ['--config', config, '--run-dir', str(run_dir)] + TINY  # budget 300, eval every 150
    term = signal.getsignal(signal.SIGTERM)
    signal_at_update(monkeypatch, 71)  # updates start at step 100: update 71 is in step 170
    assert loop.main(args) == 143
    assert 'stopped by SIGTERM at step 170 of 300' in capsys.readouterr().err
    assert not (run_dir / 'metrics.json').exists()  # not a finished run
    progress = json.loads((run_dir / 'progress.json').read_text())
    assert [row['env_steps'] for row in progress['evaluations']] == [150]
    assert progress['resumed_at_steps'] == []
    assert signal.getsignal(signal.SIGTERM) is term  # restored
    monkeypatch.undo()
    assert loop.main(args) == 0
    assert 'resumed' in capsys.readouterr().out
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    assert metrics['env_steps'] == 300 and metrics['updates'] == 201  # no step lost or redone
    assert [row['env_steps'] for row in metrics['evaluations']] == [150, 300]
    # The resume started a fresh episode at step 170: the run says so.
    assert metrics['resumed_at_steps'] == [170]
    assert json.loads((run_dir / 'progress.json').read_text())['resumed_at_steps'] == [170]


def pretrain_rows(run_dir):
    with open(run_dir / 'pretrain.csv') as handle:
        return [(row['phase'], row['step']) for row in csv.DictReader(handle)]


def _without_wall_times(run_dir):
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    for row in metrics['evaluations']:
        del row['wall_s']
    return metrics


def test_a_stop_in_critic_pretraining_keeps_bc_and_the_rerun_ends_as_if_never_stopped(
        tmp_path, monkeypatch, capsys):
    config = _config(tmp_path)  # BC 30 steps, critic pretraining 10, both logged at 0 and end
    never_stopped = tmp_path / 'never_stopped'
    assert loop.main(['--config', config, '--run-dir', str(never_stopped)] + TINY) == 0
    run_dir = tmp_path / 'run'
    args = ['--config', config, '--run-dir', str(run_dir)] + TINY
    signal_in_call(monkeypatch, updates, 'critic_pretrain_step', 1)  # seen at the step-0 log
    capsys.readouterr()
    assert loop.main(args) == 143
    err = capsys.readouterr().err
    assert 'stopped by SIGTERM in critic pretraining at step 1 of 10' in err
    assert 'continues critic pretraining' in err
    assert pretrain_rows(run_dir) == [('bc', '0'), ('bc', '29'), ('critic_pretrain', '0')]
    monkeypatch.undo()
    train_bc, calls = bc.train_bc, []
    monkeypatch.setattr(bc, 'train_bc', lambda *a, **k: calls.append(1) or train_bc(*a, **k))
    assert loop.main(args) == 0
    assert 'at critic pretraining step 1 of 10 (BC kept)' in capsys.readouterr().out
    assert calls == []  # BC was not trained again
    assert pretrain_rows(run_dir) == pretrain_rows(never_stopped)
    resumed, reference = _without_wall_times(run_dir), _without_wall_times(never_stopped)
    assert resumed['bc'] == reference['bc']
    assert resumed['evaluations'] == reference['evaluations']  # the same critic, step for step
    assert resumed['resumed_at_steps'] == []  # a resume before collection changes nothing


def test_a_stop_in_bc_keeps_its_steps_and_the_rerun_ends_as_if_never_stopped(
        tmp_path, monkeypatch, capsys):
    config = _config(tmp_path)
    never_stopped = tmp_path / 'never_stopped'
    assert loop.main(['--config', config, '--run-dir', str(never_stopped)] + TINY) == 0
    run_dir = tmp_path / 'run'
    args = ['--config', config, '--run-dir', str(run_dir)] + TINY
    signal_in_call(monkeypatch, bc, 'train_bc', 1)  # seen at BC's first log, after step 0
    capsys.readouterr()
    assert loop.main(args) == 143
    assert 'stopped by SIGTERM in BC at step 1 of 30' in capsys.readouterr().err
    assert pretrain_rows(run_dir) == [('bc', '0')]
    monkeypatch.undo()
    assert loop.main(args) == 0
    assert 'at BC step 1 of 30' in capsys.readouterr().out
    assert pretrain_rows(run_dir) == pretrain_rows(never_stopped)
    resumed, reference = _without_wall_times(run_dir), _without_wall_times(never_stopped)
    assert resumed['bc'] == reference['bc']  # BC's weights are the uninterrupted ones
    assert resumed['evaluations'] == reference['evaluations']


def test_a_rerun_with_a_policy_replaces_the_stopped_bc_and_its_rows(
        tmp_path, monkeypatch, capsys):
    config = _config(tmp_path)
    bc_run = tmp_path / 'bc'
    assert loop.main(['--config', config, '--run-dir', str(bc_run), '--method', 'bc'] + TINY) == 0
    run_dir = tmp_path / 'run'
    args = ['--config', config, '--run-dir', str(run_dir)] + TINY
    signal_in_call(monkeypatch, bc, 'train_bc', 1)
    assert loop.main(args) == 143
    monkeypatch.undo()
    assert loop.main(args + ['--policy', str(bc_run / 'policy.safetensors')]) == 0
    assert {phase for phase, _ in pretrain_rows(run_dir)} == {'critic_pretrain'}
    assert 'the given policy replaces BC, stopped at step 1 of 30' in capsys.readouterr().out
    given, rerun = _without_wall_times(bc_run), _without_wall_times(run_dir)
    assert rerun['bc'] == given['bc']  # evaluated the given policy, not the stopped BC


def test_expert_training_stops_with_a_checkpoint_and_resumes(tmp_path, monkeypatch, capsys):
    warmup = expert_training.sac_config(0, 1).replay.min_online_transitions
    args = ['--task', 'hopper', '--env-steps', str(warmup + 40), '--eval-every', '100000',
            '--eval-episodes', '2', '--checkpoint-every', '100000', '--threads', '1',
            '--out-dir', str(tmp_path / 'out'), '--work-dir', str(tmp_path / 'work'),
            '--no-progress']
    signal_at_update(monkeypatch, 21)  # update 1 is in step warmup, 21 in warmup + 20
    assert expert_training.main(args) == 143
    assert f'stopped by SIGTERM at step {warmup + 20}' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()
    monkeypatch.undo()
    assert expert_training.main(args) == 0
    out = capsys.readouterr().out
    assert f'resumed hopper at step {warmup + 20}' in out
    record = json.loads(out.strip().splitlines()[-1])
    assert record['env_steps'] == warmup + 40 and record['updates'] == 41
