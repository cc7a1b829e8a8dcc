"""Spline-flow policies: identity at init, exact likelihood, gradients, bytes, CSIL updates."""

import math

from core_fixtures import ACTION_DIM, fill_online, OBS_DIM, random_demos, small_config
from csil_ros.core.config import BCConfig, PolicyConfig
from csil_ros.core.distributions import TanhGaussian
from csil_ros.core.flows import (spline_forward, spline_inverse, spline_knots,
                                 spline_parameter_count, SplineFlow)
from csil_ros.core.learning import Learner
from csil_ros.core.policies import build_policy, HetStatPolicy
from csil_ros.core.serialization import policy_from_bytes, policy_to_bytes, PolicyFormatError
import numpy as np
import pytest
import torch
from zuko.transforms import MonotonicRQSTransform

torch.set_num_threads(1)
SMALL = {'hidden_sizes': (16,), 'num_features': 32}
KINDS = ('flow', 'flow_mlp')


def _policy(kind, seed=0, **fields):
    torch.manual_seed(seed)
    return build_policy(OBS_DIM, ACTION_DIM, PolicyConfig(kind=kind, **{**SMALL, **fields}))


def _perturb(policy, std=0.5, seed=3):
    """Give the spline head non-zero weights, as training would."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.spline_head.parameters():
            p.copy_(std * torch.randn(p.shape, generator=gen))
    return policy


def _random_flow(action_dim=1, layers=5, bins=8, seed=0, batch=1):
    gen = torch.Generator().manual_seed(seed)
    loc = 0.6 * torch.randn(batch, action_dim, generator=gen, dtype=torch.float64)
    scale = 0.2 + 0.6 * torch.rand(batch, action_dim, generator=gen, dtype=torch.float64)
    params = 1.5 * torch.randn(batch, layers, action_dim, spline_parameter_count(bins),
                               generator=gen, dtype=torch.float64)
    return SplineFlow.from_parameters(TanhGaussian(loc, scale), params, bins)


def test_stationary_flow_is_the_hetstat_policy_at_initialisation():
    flow = _policy('flow')
    hetstat = HetStatPolicy(OBS_DIM, ACTION_DIM, flow.config)
    hetstat.load_state_dict({k: v for k, v in flow.state_dict().items()
                             if not k.startswith('spline_head.')})
    obs = torch.randn(64, OBS_DIM)
    action = torch.rand(64, ACTION_DIM) * 1.98 - 0.99
    with torch.no_grad():
        ours, base = flow(obs), hetstat(obs)
        assert torch.allclose(ours.log_prob(action), base.log_prob(action), atol=1e-5)
        assert torch.allclose(ours.mode(), base.mode(), atol=1e-6)
        sample = ours.rsample(torch.Generator().manual_seed(1))
        assert torch.allclose(sample, base.rsample(torch.Generator().manual_seed(1)), atol=1e-6)


@pytest.mark.parametrize('kind', KINDS)
def test_zero_spline_parameters_are_the_identity(kind):
    dist = _policy(kind)(torch.randn(32, OBS_DIM))
    u = torch.rand(32, ACTION_DIM) * 2.0 - 1.0
    with torch.no_grad():
        action, ladj = dist.transform(u)
    assert torch.allclose(action, u, atol=1e-6)
    assert torch.allclose(ladj, torch.zeros(32), atol=1e-5)


def test_spline_equals_zukos_monotonic_rqs_transform_on_the_unit_interval():
    gen = torch.Generator().manual_seed(2)
    bins = 6
    params = 3.0 * torch.randn(200, 2, spline_parameter_count(bins), generator=gen,
                               dtype=torch.float64)
    zuko = MonotonicRQSTransform(params[..., :bins], params[..., bins:2 * bins],
                                 params[..., 2 * bins:], bound=1.0)
    knots = spline_knots(params, bins)
    x = torch.rand(200, 2, generator=gen, dtype=torch.float64) * 2.4 - 1.2  # some outside
    y, ladj = spline_forward(knots, x)
    zuko_y, zuko_ladj = zuko.call_and_ladj(x)
    assert torch.allclose(y, zuko_y, atol=1e-12) and torch.allclose(ladj, zuko_ladj, atol=1e-10)
    back, back_ladj = spline_inverse(knots, y)
    assert torch.allclose(back, zuko.inv(y), atol=1e-10) and torch.allclose(back, x, atol=1e-9)
    assert torch.allclose(back_ladj, ladj, atol=1e-8)


def test_inverse_stays_finite_for_narrow_steep_bins_in_float32():
    # Parameters 10x those at which float32 rounding put the inverse's root past its bin
    # (NaN log-slopes: a flow_mlp run diverged in the node suite); also at the end knots.
    gen = torch.Generator().manual_seed(0)
    bins = 8
    params = 10.0 * torch.randn(20000, 1, spline_parameter_count(bins), generator=gen)
    knots = spline_knots(params, bins)
    x = torch.rand(20000, 1, generator=gen) * 2.0 - 1.0
    y, ladj = spline_forward(knots, x)
    y[:100], y[100:200] = 1.0, -1.0
    back, back_ladj = spline_inverse(knots, y)
    assert torch.isfinite(back).all() and torch.isfinite(back_ladj).all()
    assert (back.abs() <= 1.0 + 1e-6).all()
    inside = slice(200, None)
    assert torch.allclose(spline_forward(knots, back)[0][inside], y[inside], atol=1e-3)


def test_density_integrates_to_one_on_the_action_interval():
    for seed in range(3):
        dist = _random_flow(seed=seed)
        grid = torch.linspace(-1.0, 1.0, 200_001, dtype=torch.float64)[:, None]
        density = dist[[0] * len(grid)].log_prob(grid).exp()
        mass = torch.trapezoid(density, grid[:, 0]).item()
        assert abs(mass - 1.0) < 2e-3, f'seed {seed}: density integrates to {mass}'


def test_change_of_variables_matches_the_autograd_jacobian():
    dist = _random_flow(action_dim=3, seed=4)
    u = torch.tensor([[-0.7, 0.1, 0.95]], dtype=torch.float64)
    action, ladj = dist.transform(u)
    jacobian = torch.autograd.functional.jacobian(lambda x: dist.transform(x)[0], u)[0, :, 0]
    assert torch.allclose(ladj[0], torch.logdet(jacobian), atol=1e-9)
    recovered, inverse_ladj = dist.inverse(action)
    assert torch.allclose(recovered, u, atol=1e-9) and torch.allclose(inverse_ladj, ladj)
    assert torch.allclose(dist.log_prob(action), dist.base.log_prob(u) - ladj, atol=1e-9)


@pytest.mark.parametrize('kind', KINDS)
def test_samples_are_reparameterised_and_their_log_prob_is_exact(kind):
    # float64: inverting five splines in float32 moves peaked log-probs by ~1e-3 nats.
    policy = _perturb(_policy(kind)).double()
    dist = policy(torch.randn(128, OBS_DIM, dtype=torch.float64))
    action = dist.rsample(torch.Generator().manual_seed(0))
    assert action.abs().max() <= 1.0
    log_prob = dist.log_prob(action)  # from the forward pass of the sample
    assert torch.allclose(log_prob, dist.log_prob(action.clone()), atol=1e-6)  # by inversion
    (action.square().sum() - log_prob.sum()).backward()
    grads = {name: p.grad for name, p in policy.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    assert grads['spline_head.linear.weight'].abs().sum() > 0
    assert grads['loc_weights' if kind == 'flow' else 'loc_layer.weight'].abs().sum() > 0


def test_likelihood_gradients_reach_the_splines_from_identity():
    policy = _policy('flow')
    loss, metrics = policy.bc_loss(torch.randn(64, OBS_DIM), torch.rand(64, ACTION_DIM) - 0.5,
                                   BCConfig(flow_mode_weight=0.0))
    loss.backward()
    assert policy.spline_head.linear.weight.grad.abs().sum() > 0
    assert set(metrics) == {'bc_mse', 'bc_nll'} and torch.isclose(metrics['bc_nll'], loss)


@pytest.mark.parametrize('kind', KINDS)
def test_mode_weight_adds_the_deterministic_actions_squared_error(kind):
    policy = _perturb(_policy(kind))
    obs, action = torch.randn(64, OBS_DIM), torch.rand(64, ACTION_DIM) - 0.5
    plain, plain_metrics = policy.bc_loss(obs, action, BCConfig(flow_mode_weight=0.0))
    weighted, metrics = policy.bc_loss(obs, action, BCConfig(flow_mode_weight=10.0))
    mse = (policy(obs).mode() - action).square().mean()
    assert torch.isclose(plain, plain_metrics['bc_nll'])
    assert torch.isclose(weighted, metrics['bc_nll'] + 10.0 * mse)
    assert torch.isclose(metrics['bc_mse'], mse) and mse > 0
    # The mode term trains the latent mean path too, not only the splines.
    policy.zero_grad()
    (weighted - metrics['bc_nll']).backward()
    loc = policy.loc_weights if kind == 'flow' else policy.loc_layer.weight
    assert loc.grad.abs().sum() > 0


@pytest.mark.parametrize('weight', [-1.0, float('nan'), float('inf')])
def test_mode_weight_must_be_finite_and_non_negative(weight):
    with pytest.raises(ValueError, match='flow_mode_weight'):
        BCConfig(flow_mode_weight=weight)


@pytest.mark.parametrize('kind', KINDS)
def test_construction_and_sampling_are_deterministic_under_a_seed(kind):
    first, second = _perturb(_policy(kind, seed=5)), _perturb(_policy(kind, seed=5))
    assert all(torch.equal(a, b) for a, b in zip(first.state_dict().values(),
                                                 second.state_dict().values()))
    obs = torch.randn(16, OBS_DIM)
    draws = [p(obs).rsample(torch.Generator().manual_seed(9)) for p in (first, second)]
    assert torch.equal(*draws)


@pytest.mark.parametrize('kind', KINDS)
def test_policy_bytes_round_trip(kind):
    policy = _perturb(_policy(kind, flow_layers=3, flow_bins=6))
    data = policy_to_bytes(policy, version=4, step=11)
    loaded, info = policy_from_bytes(data)
    assert type(loaded) is type(policy) and info.config == policy.config
    assert (info.config.flow_layers, info.config.flow_bins) == (3, 6)
    obs, action = torch.randn(16, OBS_DIM), torch.rand(16, ACTION_DIM) * 1.8 - 0.9
    with torch.no_grad():
        ours, theirs = policy(obs), loaded(obs)
        assert torch.equal(ours.log_prob(action), theirs.log_prob(action))
        assert torch.equal(ours.mode(), theirs.mode())
    hetstat = build_policy(OBS_DIM, ACTION_DIM, PolicyConfig(**SMALL))
    with pytest.raises(PolicyFormatError, match='architecture differs'):
        policy_from_bytes(data, expected_architecture={
            'obs_dim': OBS_DIM, 'action_dim': ACTION_DIM, 'policy': hetstat.config.to_dict()})


@pytest.mark.parametrize('kind', KINDS)
def test_bc_and_csil_updates_run_with_a_flow_policy(kind):
    config = small_config('csil')
    config.policy = PolicyConfig(kind=kind, **SMALL)
    learner = Learner(OBS_DIM, ACTION_DIM, config, random_demos())
    bc = learner.pretrain_policy(progress=False)
    assert math.isfinite(bc['bc_nll']) and math.isfinite(bc['bc_mse'])
    learner.start_finetuning()
    assert isinstance(learner.nets.reference(torch.zeros(2, OBS_DIM)), SplineFlow)
    critic = learner.pretrain_critic(progress=False)
    assert math.isfinite(critic['sq_bellman_error'])
    fill_online(learner)
    for _ in range(3):
        metrics = {k: float(v) for k, v in learner.update().items()}
        assert all(np.isfinite(list(metrics.values()))), metrics
    assert learner.counters['updates'] == 3
    action = learner.act(np.zeros(OBS_DIM), deterministic=True)
    assert action.shape == (ACTION_DIM,) and np.abs(action).max() <= 1.0
    policy, _ = policy_from_bytes(learner.export_policy(version=2))
    assert type(policy) is type(learner.policy)
