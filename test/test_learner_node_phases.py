"""
The learner node stopped (SIGINT) or killed (kill -9) in BC or critic pretraining, then restarted.

Real processes over real DDS, with a replay stand-in (`learner_fixtures`): the restart continues
the stopped phase, skips the finished ones, and publishes nothing from an unfinished BC.
"""

import signal

from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.learning import Learner
from csil_ros.core.rate_limiter import RateLimiter
from csil_ros.nodes.learner_parameters import learner_config, PARAMETERS
from learner_fixtures import (ACTION_DIM, demonstrations, LearnerProcess, MIN_ONLINE, OBS_DIM,
                              published_stand_in, stopped_cleanly, stream_rows)
import pytest


@pytest.fixture
def stand_in(tmp_path):
    """Yield a replay stand-in with demonstrations published."""
    with published_stand_in(tmp_path) as replay:
        yield replay


def _sigint_in_phase(stand_in, run_dir, phase):
    """Start a learner whose `phase` (bc or critic_pretrain) never ends; SIGINT it there."""
    learner = LearnerProcess(run_dir, **{phase: {'steps': 10**7, 'batch_size': 32}})
    try:
        assert stand_in.spin_until(lambda: stand_in.latest('phase') == phase, 60.0), \
            learner.output()
        stopped_cleanly(learner, signal.SIGINT, within=15.0)
    finally:
        learner.stop()


def _restart_until_updates(stand_in, run_dir, rows, **overrides):
    """Restart the learner on run_dir with the default phases, feed rows, stop after them."""
    allowed = RateLimiter(1.0, MIN_ONLINE).allowed_updates(rows)
    stand_in.add(stream_rows(1, rows))
    stand_in.status.clear()
    learner = LearnerProcess(run_dir, **overrides)
    try:
        assert stand_in.spin_until(lambda: stand_in.latest('updates') == allowed, 60.0), \
            learner.output()
        phases = {s['phase'] for s in stand_in.status}
        stopped_cleanly(learner)
    finally:
        learner.stop()
    return learner.output(), phases, allowed


def test_sigint_during_bc_keeps_its_steps_and_the_restart_continues_bc(stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    _sigint_in_phase(stand_in, run_dir, 'bc')
    assert not stand_in.weights  # nothing published from an unfinished BC
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'bc' and state['node']['weights_version'] == 0
    done = state['learner']['phase']['done']
    assert state['learner']['phase']['name'] == 'bc' and done > 0
    assert state['learner']['counters']['bc_steps'] == 0  # counted when the phase ends
    # The restart asks for 50 BC steps: a phase that has taken more ends at once with them.
    output, phases, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30)
    assert f'resumed in BC at step {done} of 10000000' in output and 'BC continues' in output
    assert min(stand_in.weights) == 1  # BC's policy is still version 1
    counters = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (max(50, done), 50)
    assert counters['updates'] == allowed


def test_sigint_during_critic_pretraining_keeps_bc_and_the_restart_continues_it(
        stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    _sigint_in_phase(stand_in, run_dir, 'critic_pretrain')
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'critic_pretrain'
    assert state['learner']['counters']['bc_steps'] == 50
    done = state['learner']['phase']['done']
    assert state['learner']['phase']['name'] == 'critic_pretrain' and done > 0
    output, phases, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30)
    assert 'bc' not in phases
    assert f'BC kept, critic pretraining continues at step {done} of 10000000' in output
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'online' and 'phase' not in state['learner']
    counters = state['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (50, max(50, done))
    assert counters['updates'] == allowed


def test_kill_9_during_critic_pretraining_keeps_bc_and_the_restart_redoes_that_phase(
        stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    learner = LearnerProcess(run_dir, critic_pretrain={'steps': 10**7, 'batch_size': 32})
    try:
        assert stand_in.spin_until(lambda: stand_in.latest('phase') == 'critic_pretrain',
                                   60.0), learner.output()
        learner.process.kill()  # SIGKILL: only the checkpoint written before the phase
        assert learner.process.wait(timeout=10.0) == -signal.SIGKILL
    finally:
        learner.stop()
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'critic_pretrain' and 'phase' not in state['learner']
    assert state['learner']['counters']['bc_steps'] == 50
    output, phases, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30)
    assert 'bc' not in phases and 'BC kept, critic pretraining restarts' in output
    counters = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (50, 50)
    assert counters['updates'] == allowed


def test_a_restart_in_bc_with_a_pretrained_policy_uses_it_and_pretrains_the_critic(
        stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    _sigint_in_phase(stand_in, run_dir, 'bc')
    done = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['phase']['done']
    values = {name: entry[0] for name, entry in PARAMETERS.items()}
    values.update({'policy.hidden_sizes': [32, 32], 'policy.num_features': 32})
    policy = tmp_path / 'pretrained.safetensors'
    policy.write_bytes(Learner(OBS_DIM, ACTION_DIM, learner_config(values),
                               demonstrations()).export_policy(7))
    output, _, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30,
                                                pretrained_policy=str(policy))
    assert f"instead of the checkpoint's BC ({done} of 10000000 steps, dropped)" in output
    assert min(stand_in.weights) == 1  # the given policy, published once it replaced BC
    counters = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (0, 50)
    assert counters['updates'] == allowed
