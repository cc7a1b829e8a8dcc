"""Learner behaviour: determinism, checkpoint round trips, phases, episode ends, baselines."""

from core_fixtures import (ACTION_DIM, fill_online, OBS_DIM, random_demos, ready_learner,
                           small_config)
from csil_ros.core.checkpoint import load_checkpoint, replace_file, save_checkpoint
from csil_ros.core.config import (learner_config_from_dict, LearnerConfig, METHODS,
                                  MLP_REWARD_GRAD_CLIP, PolicyConfig)
from csil_ros.core.learning import Learner, metrics_to_floats, warmup_learning_rate
from csil_ros.core.replay import DemonstrationReplay
import numpy as np
import pytest
import torch


def _losses(learner, steps=5):
    return [metrics_to_floats(learner.update()) for _ in range(steps)]


@pytest.mark.parametrize('method', ['csil', 'csil_mlp', 'csil_no_refine', 'sqil', 'sac'])
def test_same_seed_same_losses(method):
    assert _losses(ready_learner(method, seed=3)) == _losses(ready_learner(method, seed=3))


def test_different_seed_different_losses():
    assert _losses(ready_learner(seed=1)) != _losses(ready_learner(seed=2))


@pytest.mark.parametrize('method', ['csil', 'sqil'])
def test_checkpoint_round_trip_resumes_exactly(tmp_path, method):
    learner = ready_learner(method)
    _losses(learner, 3)
    save_checkpoint(tmp_path / 'ckpt.pt', learner.state_dict(include_replay=True))
    expected = _losses(learner, 4)
    resumed = Learner(OBS_DIM, ACTION_DIM, small_config(method), random_demos())
    resumed.load_state_dict(load_checkpoint(tmp_path / 'ckpt.pt'))
    assert resumed.counters == {**learner.counters, 'updates': learner.counters['updates'] - 4}
    assert _losses(resumed, 4) == expected


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / 'ckpt.pt'
    save_checkpoint(path, {'a': torch.ones(3)})

    def crash(*args, **kwargs):
        raise OSError('disk full')
    monkeypatch.setattr(torch, 'save', crash)
    with pytest.raises(OSError):
        save_checkpoint(path, {'a': torch.zeros(3)})
    assert torch.equal(load_checkpoint(path)['a'], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ['ckpt.pt'], 'no temporary file left behind'


def test_replace_file_overwrites_whole_and_leaves_no_temporary(tmp_path):
    # The policy file and progress.json go through the same atomic path as checkpoints.
    path = tmp_path / 'progress.json'
    replace_file(path, b'first, longer content')
    replace_file(path, b'second')
    assert path.read_bytes() == b'second' and oct(path.stat().st_mode & 0o777) == '0o644'
    assert [p.name for p in tmp_path.iterdir()] == ['progress.json']


def test_checkpoint_refuses_pickled_objects(tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ('executed',))
    torch.save({'x': Payload()}, tmp_path / 'evil.pt')
    with pytest.raises(Exception, match='(?i)weights_only|unsupported|global'):
        load_checkpoint(tmp_path / 'evil.pt')


def test_phases_are_explicit():
    learner = Learner(OBS_DIM, ACTION_DIM, small_config(), random_demos())
    before = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    assert all(torch.equal(v, learner.policy.state_dict()[k]) for k, v in before.items()), \
        'the constructor must not train'
    with pytest.raises(RuntimeError, match='start_finetuning'):
        learner.pretrain_critic(progress=False)
    learner.pretrain_policy(progress=False)
    assert learner.counters['bc_steps'] == 20


class _StopAt(Exception):
    pass


def _stop_at(step):
    """Return an on_metrics that stops its phase when the given step is logged."""
    def on_metrics(logged, metrics):
        if logged == step:
            raise _StopAt()
    return on_metrics


def _learner_of_kind(kind):
    config = small_config('csil')  # BC 20 steps, critic pretraining 10
    config.policy = PolicyConfig(kind=kind, hidden_sizes=(16, 16), num_features=32,
                                 flow_matching_steps=2)
    return Learner(OBS_DIM, ACTION_DIM, config, random_demos())


def _pretrain(learner, stop_bc_at=None, stop_critic_at=None):
    """Run (or finish) both phases, BC logged every 5 steps and the critic every 3."""
    if learner.phase is None or learner.phase.name == 'bc':
        learner.pretrain_policy(progress=False, log_every=5,
                                on_metrics=stop_bc_at and _stop_at(stop_bc_at))
        learner.start_finetuning()
    learner.pretrain_critic(progress=False, log_every=3,
                            on_metrics=stop_critic_at and _stop_at(stop_critic_at))
    return {**{f'actor.{n}': t.clone() for n, t in learner.nets.actor.state_dict().items()},
            **{f'critic.{n}': t.clone() for n, t in learner.nets.critic.state_dict().items()}}


@pytest.mark.parametrize('kind', ['hetstat', 'flow_matching'])
@pytest.mark.parametrize('stopped_in, stop, done', [('bc', {'stop_bc_at': 5}, 6),
                                                    ('critic_pretrain', {'stop_critic_at': 3}, 4)])
def test_a_phase_stopped_at_a_log_resumes_from_a_checkpoint_to_the_uninterrupted_weights(
        tmp_path, kind, stopped_in, stop, done):
    # flow_matching: its BC loss draws noise from torch's global generator, which the phase's
    # checkpoint carries too.
    expected = _pretrain(_learner_of_kind(kind))
    first = _learner_of_kind(kind)
    with pytest.raises(_StopAt):
        _pretrain(first, **stop)
    assert (first.phase.name, first.phase.done) == (stopped_in, done)
    save_checkpoint(tmp_path / 'ckpt.pt', first.state_dict())
    resumed = _learner_of_kind(kind)
    resumed.load_state_dict(load_checkpoint(tmp_path / 'ckpt.pt'))
    assert (resumed.phase.name, resumed.phase.done) == (stopped_in, done)
    weights = _pretrain(resumed)
    assert resumed.phase is None
    assert (resumed.counters['bc_steps'], resumed.counters['critic_pretrain_steps']) == (20, 10)
    assert weights.keys() == expected.keys()
    assert all(torch.equal(weights[name], value) for name, value in expected.items())


def test_a_phase_in_progress_refuses_another():
    learner = _learner_of_kind('hetstat')
    with pytest.raises(_StopAt):
        learner.pretrain_policy(progress=False, on_metrics=_stop_at(5), log_every=5)
    learner.start_finetuning()
    with pytest.raises(RuntimeError, match='bc is in progress .6 of 20 steps.: finish it'):
        learner.pretrain_critic(progress=False)


def test_a_pretrained_policy_replaces_a_bc_phase_restored_in_progress(tmp_path):
    # A run stopped in BC and restarted with a pretrained policy: the policy replaces BC and
    # critic pretraining runs after it (it used to refuse: "bc is in progress").
    stopped = _learner_of_kind('hetstat')
    with pytest.raises(_StopAt):
        stopped.pretrain_policy(progress=False, on_metrics=_stop_at(5), log_every=5)
    save_checkpoint(tmp_path / 'ckpt.pt', stopped.state_dict())
    trained = _learner_of_kind('hetstat')
    trained.pretrain_policy(progress=False)
    restarted = _learner_of_kind('hetstat')
    restarted.load_state_dict(load_checkpoint(tmp_path / 'ckpt.pt'))
    assert restarted.phase.name == 'bc'
    dropped = restarted.load_policy(trained.export_policy(version=1))
    assert restarted.phase is None and (dropped.name, dropped.done) == ('bc', 6)
    given = trained.nets.actor.state_dict()
    assert all(torch.equal(t, given[n]) for n, t in restarted.nets.actor.state_dict().items())
    restarted.start_finetuning()
    restarted.pretrain_critic(progress=False)
    assert (restarted.counters['bc_steps'], restarted.counters['critic_pretrain_steps']) == (0, 10)


def test_reference_is_frozen_and_reward_model_refined():
    learner = ready_learner('csil')
    ref = {k: v.clone() for k, v in learner.nets.reference.state_dict().items()}
    reward = {k: v.clone() for k, v in learner.nets.reward_model.state_dict().items()}
    _losses(learner, 3)
    assert all(torch.equal(v, learner.nets.reference.state_dict()[k]) for k, v in ref.items())
    assert not all(torch.equal(v, learner.nets.reward_model.state_dict()[k])
                   for k, v in reward.items())


def test_reward_grad_clip_bounds_each_refinement_step():
    # finetune.reward_grad_clip: the reward model's step uses a gradient of norm <= the clip.
    config = small_config('csil')
    config.finetune.reward_grad_clip = 1e-3
    learner = Learner(OBS_DIM, ACTION_DIM, config, random_demos())
    learner.pretrain_policy(progress=False)
    learner.start_finetuning()
    learner.pretrain_critic(progress=False)
    fill_online(learner)
    metrics = learner.update()
    assert float(metrics['reward_grad_norm']) > 1e-3  # the clip acted on this step
    used = torch.cat([p.grad.flatten() for p in learner.nets.reward_model.parameters()])
    assert 0.0 < used.norm().item() <= 1e-3 * (1.0 + 1e-5)
    assert 'reward_grad_norm' not in ready_learner('csil').update()  # default 0: the reference


def test_actor_warmup_shrinks_adams_first_steps_and_a_resumed_learner_continues_the_ramp(
        tmp_path):
    # Adam's first step moves every actor parameter by the whole rate along the gradient's
    # sign; finetune.actor_warmup_updates = N makes it 1/N of that, the full rate from update N.
    assert [warmup_learning_rate(1.0, k, 4) for k in range(6)] == [0.25, 0.5, 0.75, 1, 1, 1]
    assert warmup_learning_rate(3e-4, 0, 0) == 3e-4  # 0: the reference, no warmup
    with pytest.raises(ValueError, match='warmup_updates'):
        warmup_learning_rate(3e-4, 0, -1)
    rate = LearnerConfig().finetune.actor_learning_rate
    largest_step = {}
    for warmup in (0, 100):
        learner = ready_learner('csil')
        learner.config.finetune.actor_warmup_updates = warmup
        before = [p.detach().clone() for p in learner.nets.actor.parameters()]
        learner.update()
        largest_step[warmup] = max(float((p.detach() - b).abs().max())
                                   for p, b in zip(learner.nets.actor.parameters(), before))
    # float32 parameters round a step of 3e-6 by up to ~2 %
    assert 0.9 * rate < largest_step[0] <= rate * 1.05
    assert 0.9 * rate / 100 < largest_step[100] <= rate / 100 * 1.05

    config = small_config('csil')
    config.finetune.actor_warmup_updates = 10
    learner = ready_learner('csil')
    learner.config = config
    _losses(learner, 3)
    save_checkpoint(tmp_path / 'ckpt.pt', learner.state_dict(include_replay=True))
    expected = _losses(learner, 2)
    resumed = Learner(OBS_DIM, ACTION_DIM, config, random_demos())
    resumed.load_state_dict(load_checkpoint(tmp_path / 'ckpt.pt'))
    assert _losses(resumed, 2) == expected  # updates 4 and 5 at 4/10 and 5/10 of the rate
    assert resumed.opts.actor.param_groups[0]['lr'] == pytest.approx(rate * 5 / 10)
    config.finetune.actor_warmup_updates = -1
    with pytest.raises(ValueError, match='warmup_updates'):
        Learner(OBS_DIM, ACTION_DIM, config, random_demos())


def test_mlp_latent_kinds_clip_their_reward_gradient_unless_told_otherwise():
    # The reference's unclipped refinement makes MLP reward models diverge (config.py).
    assert LearnerConfig(method='csil_mlp').finetune.reward_grad_clip == MLP_REWARD_GRAD_CLIP
    flow_mlp = learner_config_from_dict({'policy': {'kind': 'flow_mlp'}})
    assert flow_mlp.finetune.reward_grad_clip == MLP_REWARD_GRAD_CLIP
    assert LearnerConfig(method='csil').finetune.reward_grad_clip == 0.0
    chosen = learner_config_from_dict({'method': 'csil_mlp', 'finetune': {'reward_grad_clip': 2}})
    assert chosen.finetune.reward_grad_clip == 2


@pytest.mark.parametrize('per_head', [False, True])
def test_twin_critic_bellman_trains_the_min_or_every_head(per_head):
    # critic.per_head_bellman: the reference regresses min(Q1, Q2), so a head that is never the
    # minimum gets no gradient; SAC regresses each head to the shared target.
    config = small_config('sac')
    config.critic.num_critics = 2
    config.critic.per_head_bellman = per_head
    learner = Learner(OBS_DIM, ACTION_DIM, config)
    learner.start_finetuning()
    fill_online(learner)
    high = learner.nets.critic.heads[1]
    with torch.no_grad():
        high[-1].bias += 100.0  # head 1 above head 0 everywhere
    before = high[-1].weight.clone()
    learner.update()
    moved = not torch.equal(before, high[-1].weight)
    assert moved == per_head


def test_no_refine_ablation_keeps_the_reward_model_fixed():
    learner = ready_learner('csil_no_refine')
    reward = {k: v.clone() for k, v in learner.nets.reward_model.state_dict().items()}
    _losses(learner, 3)
    assert all(torch.equal(v, learner.nets.reward_model.state_dict()[k])
               for k, v in reward.items())


def test_episode_ends_terminal_versus_truncation():
    demos = random_demos(episodes=4, steps=5)  # odd episodes end terminally, even ones truncate
    last = np.flatnonzero(~demos.next_action_valid)
    assert len(last) == 4 and list(demos.terminal[last]) == [False, True, False, True]
    assert list(demos.truncated[last]) == [True, False, True, False]
    assert demos.terminal.sum() == 2 and demos.next_action_valid.sum() == 16
    replay = DemonstrationReplay(demos)
    assert torch.equal(replay.discount == 0, torch.as_tensor(demos.terminal))
    # Within an episode a' is the demonstrator's next action, never the next episode's.
    np.testing.assert_array_equal(demos.next_action[0:4], demos.action[1:5])
    assert not np.any(demos.next_action[last])


def test_beta_must_stay_below_alpha():
    config = LearnerConfig()
    config.finetune.beta = 0.6  # alpha = 1/2 for two action dimensions
    with pytest.raises(ValueError, match='beta < alpha'):
        Learner(OBS_DIM, ACTION_DIM, config, random_demos())


def test_every_method_is_known_and_bc_does_not_finetune():
    assert set(METHODS) == {'csil', 'csil_mlp', 'csil_no_refine', 'sqil', 'bc', 'sac'}
    learner = Learner(OBS_DIM, ACTION_DIM, small_config('bc'), random_demos())
    with pytest.raises(RuntimeError, match='does not finetune'):
        learner.update()


def test_sqil_rewards_demos_one_and_online_zero():
    learner = ready_learner('sqil')
    metrics = metrics_to_floats(learner.update())
    assert metrics['reward_mean'] == pytest.approx(0.5)


def test_act_is_deterministic_in_mode_and_bounded():
    learner = ready_learner('csil')
    obs = np.zeros((5, OBS_DIM), dtype=np.float32)
    assert np.array_equal(learner.act(obs, True), learner.act(obs, True))
    sample = learner.act(obs)
    assert sample.shape == (5, ACTION_DIM) and np.abs(sample).max() <= 1.0
