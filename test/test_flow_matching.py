"""Flow-matching policies: prior at init, exact divergence, likelihood numerics, CSIL updates."""

import math

from core_fixtures import ACTION_DIM, fill_online, OBS_DIM, random_demos, small_config
from csil_ros.core.config import PolicyConfig
from csil_ros.core.distributions import TanhGaussian
from csil_ros.core.flow_matching import FlowMatchingDistribution
from csil_ros.core.learning import Learner
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_from_bytes, policy_to_bytes
import numpy as np
import pytest
import torch

torch.set_num_threads(1)
KINDS = ('flow_matching', 'flow_matching_mlp')


def _policy(kind, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0, **fields):
    torch.manual_seed(seed)
    config = PolicyConfig(kind=kind, hidden_sizes=(16, 16), num_features=32, **fields)
    return build_policy(obs_dim, action_dim, config)


def _perturb(policy, std=0.3, seed=3):
    """Give the zero-initialised velocity head non-zero weights, as training would."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.startswith('velocity'):
                p.copy_(std * torch.randn(p.shape, generator=gen))
    return policy


@pytest.mark.parametrize('kind', KINDS)
def test_zero_velocity_is_the_tanh_gaussian_prior(kind):
    dist = _policy(kind)(torch.randn(32, OBS_DIM))
    std = torch.full((32, ACTION_DIM), math.sqrt(0.75))
    prior = TanhGaussian(torch.zeros(32, ACTION_DIM), std)
    action = torch.rand(32, ACTION_DIM) * 1.9 - 0.95
    assert torch.allclose(dist.log_prob(action), prior.log_prob(action), atol=1e-5)
    sample = dist.rsample(torch.Generator().manual_seed(1))
    assert torch.allclose(sample, prior.rsample(torch.Generator().manual_seed(1)), atol=1e-6)
    assert torch.equal(dist.mode(), torch.zeros(32, ACTION_DIM))


def test_divergence_is_the_trace_of_the_autograd_jacobian():
    policy = _perturb(_policy('flow_matching_mlp', action_dim=3), std=1.0).double()
    dist = policy(torch.randn(1, OBS_DIM, dtype=torch.float64))
    z = torch.tensor([[0.3, -1.2, 0.7]], dtype=torch.float64)
    _, divergence = dist._velocity_and_divergence(z, 0.4, graph=False)
    t = torch.full((1, 1), 0.4, dtype=torch.float64)
    jacobian = torch.autograd.functional.jacobian(lambda x: dist.velocity(dist.context, x, t), z)
    assert torch.allclose(divergence, torch.trace(jacobian[0, :, 0]).reshape(1), atol=1e-10)


def test_density_integrates_to_about_one_and_sampling_agrees_with_inversion():
    policy = _perturb(_policy('flow_matching_mlp', action_dim=1, flow_matching_steps=32),
                      std=0.3).double()
    obs = torch.randn(1, OBS_DIM, dtype=torch.float64)
    grid = torch.linspace(-0.999, 0.999, 20_001, dtype=torch.float64)[:, None]
    with torch.no_grad():
        density = policy(obs.expand(len(grid), -1)).log_prob(grid).exp()
    # The ODE's change of variables is discretised: normalised up to O(1 / steps).
    assert abs(torch.trapezoid(density, grid[:, 0]).item() - 1.0) < 0.01
    errors = {}
    for steps in (4, 32):
        policy.config.flow_matching_steps = steps
        dist = policy(obs.expand(256, -1))
        with torch.no_grad():
            action = dist.rsample(torch.Generator().manual_seed(0))
            errors[steps] = (dist.log_prob(action) - dist.log_prob(action.clone())).abs().mean()
    assert errors[32] < 0.01 and errors[32] < 0.5 * errors[4], errors  # Euler: O(1 / steps)


@pytest.mark.parametrize('kind', KINDS)
def test_samples_and_likelihoods_are_differentiable(kind):
    policy = _perturb(_policy(kind))
    obs = torch.randn(64, OBS_DIM)
    dist = policy(obs)
    action = dist.rsample(torch.Generator().manual_seed(0))
    (action.square().sum() - dist.log_prob(action).sum()).backward()
    head = 'velocity_weights' if kind == 'flow_matching' else 'velocity_layer.weight'
    grads = dict(policy.named_parameters())
    assert grads[head].grad.abs().sum() > 0 and grads['state_layer.weight'].grad.abs().sum() > 0
    demo = torch.rand(64, ACTION_DIM) * 1.8 - 0.9
    demo.requires_grad_(True)
    (grad,) = torch.autograd.grad(policy(obs).log_prob(demo).sum(), demo)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0  # what the actor's KL needs
    policy.zero_grad()
    loss, metrics = policy.bc_loss(obs, demo.detach())
    loss.backward()
    assert grads[head].grad.abs().sum() > 0 and set(metrics) == {'bc_flow_matching'}


def test_a_sample_drawn_without_gradients_gets_the_log_prob_of_its_own_path():
    policy = _perturb(_policy('flow_matching_mlp'), std=1.0)
    obs = torch.randn(16, OBS_DIM)
    with torch.no_grad():
        acting = policy(obs)
        action = acting.rsample(torch.Generator().manual_seed(4))
        lazy = acting.log_prob(action)
    training = policy(obs)
    same = training.rsample(torch.Generator().manual_seed(4))
    assert torch.equal(action, same.detach())
    assert torch.allclose(lazy, training.log_prob(same).detach(), atol=1e-6)


@pytest.mark.parametrize('kind', KINDS)
def test_policy_bytes_round_trip(kind):
    policy = _perturb(_policy(kind, flow_matching_steps=3))
    loaded, info = policy_from_bytes(policy_to_bytes(policy, version=2, step=5))
    assert type(loaded) is type(policy) and info.config == policy.config
    assert loaded.stationary == (kind == 'flow_matching')
    obs, action = torch.randn(8, OBS_DIM), torch.rand(8, ACTION_DIM) * 1.8 - 0.9
    with torch.no_grad():
        assert torch.equal(policy(obs).log_prob(action), loaded(obs).log_prob(action))
        assert torch.equal(policy(obs).mode(), loaded(obs).mode())


@pytest.mark.parametrize('kind', KINDS)
def test_bc_and_csil_updates_run_with_a_flow_matching_policy(kind):
    config = small_config('csil')
    config.policy = PolicyConfig(kind=kind, hidden_sizes=(16, 16), num_features=32,
                                 flow_matching_steps=2)
    learner = Learner(OBS_DIM, ACTION_DIM, config, random_demos())
    assert math.isfinite(learner.pretrain_policy(progress=False)['bc_flow_matching'])
    learner.start_finetuning()
    assert isinstance(learner.nets.reference(torch.zeros(2, OBS_DIM)), FlowMatchingDistribution)
    assert math.isfinite(learner.pretrain_critic(progress=False)['sq_bellman_error'])
    fill_online(learner)
    for _ in range(3):
        metrics = {k: float(v) for k, v in learner.update().items()}
        assert all(np.isfinite(list(metrics.values()))), metrics
    action = learner.act(np.zeros(OBS_DIM), deterministic=True)
    assert action.shape == (ACTION_DIM,) and np.abs(action).max() <= 1.0
