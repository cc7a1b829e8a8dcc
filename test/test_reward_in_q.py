"""
CSIL's reward_in_q option and the demonstration-only action-Jacobian penalty.

With reward_in_q the critic learns the continuation C(s, a) = gamma E[V(s')], V(s') =
r(s', a') + C(s', a') - beta KL, and the actor maximises r(s, a) + C(s, a) with the reward
model's coherent reward differentiated through the action.
"""

from core_fixtures import ready_learner
from csil_ros.core import losses, updates
from csil_ros.core.replay import Batch
import torch


def _batch(rows, obs_dim=6, action_dim=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(observation=torch.randn(rows, obs_dim, generator=g),
                 action=torch.tanh(torch.randn(rows, action_dim, generator=g)),
                 next_observation=torch.randn(rows, obs_dim, generator=g),
                 discount=torch.ones(rows))


def test_jacobian_penalty_averages_over_the_demonstration_rows_only():
    critic = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    action = torch.randn(10, 3, requires_grad=True)
    q = critic(action).squeeze(-1)
    mixed = losses.action_jacobian_penalty(q[:4], action, 4)
    alone_action = action[:4].detach().requires_grad_(True)
    alone = losses.action_jacobian_penalty(critic(alone_action).squeeze(-1), alone_action)
    assert torch.allclose(mixed, alone)
    # Without the row count the six zero rows dilute the mean: sqrt(4 / 10) of it.
    diluted = losses.action_jacobian_penalty(critic(action).squeeze(-1)[:4], action)
    assert torch.allclose(diluted, alone * (0.4 ** 0.5), rtol=1e-5)


def test_reward_in_q_sarsa_target_is_the_discounted_next_value_without_reward():
    learner = ready_learner('csil')
    s, nets = learner.settings, learner.nets
    s.reward_in_q = True
    demo = _batch(16, seed=1)
    demo.next_action = torch.tanh(torch.randn(16, 2, generator=torch.Generator().manual_seed(2)))
    demo.next_action_valid = torch.ones(16, dtype=torch.bool)
    with torch.no_grad():
        next_reward = losses.coherent_reward(
            nets.reference(demo.next_observation).log_prob(demo.next_action),
            s.prior_log_prob, s.alpha)
        continuation = nets.target_critic(demo.next_observation, demo.next_action)
        expected = s.gamma * (next_reward + continuation).clamp(max=s.max_value)
    optimizer = torch.optim.SGD(nets.critic.parameters(), lr=0.0)
    metrics = updates.critic_pretrain_step(nets, optimizer, demo, s, torch.Generator())
    assert torch.allclose(metrics['target_mean'], expected.mean(), rtol=1e-5)
    s.reward_in_q = False
    metrics = updates.critic_pretrain_step(nets, optimizer, demo, s, torch.Generator())
    assert not torch.allclose(metrics['target_mean'], expected.mean(), rtol=1e-3)


def test_reward_in_q_actor_term_differentiates_the_action_not_the_reward_model():
    learner = ready_learner('csil')
    s, nets = learner.settings, learner.nets
    obs = torch.randn(64, 6, generator=torch.Generator().manual_seed(4))
    action = torch.tanh(torch.randn(64, 2, generator=torch.Generator().manual_seed(5)))
    frozen_action = action.clone().requires_grad_(True)
    frozen = losses.coherent_reward(
        updates._frozen_call(nets.reward_model, obs).log_prob(frozen_action),
        s.prior_log_prob, s.alpha)
    (frozen_grad,) = torch.autograd.grad(frozen.sum(), frozen_action)
    assert all(p.grad is None for p in nets.reward_model.parameters())
    live_action = action.clone().requires_grad_(True)
    live = losses.coherent_reward(
        nets.reward_model(obs).log_prob(live_action), s.prior_log_prob, s.alpha)
    (live_grad,) = torch.autograd.grad(live.sum(), live_action)
    assert torch.allclose(frozen, live) and torch.allclose(frozen_grad, live_grad)
    assert frozen_grad.abs().sum() > 0


def test_reward_in_q_updates_run_and_stay_finite():
    learner = ready_learner('csil')
    learner.settings.reward_in_q = True
    for _ in range(3):
        metrics = learner.update()
    assert all(torch.isfinite(v) for v in metrics.values())
