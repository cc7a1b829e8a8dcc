"""Numerics of the tanh-Gaussian: log-probs, clipping at the bounds, sampling, entropy."""

import math

from csil_ros.core.distributions import LOG_PROB_THRESHOLD, TanhGaussian
import pytest
import torch
from torch.distributions import Independent, Normal, TanhTransform, TransformedDistribution


def _reference(loc, scale):
    return Independent(
        TransformedDistribution(Normal(loc, scale), [TanhTransform(cache_size=1)]), 1)


def test_log_prob_matches_torch_away_from_bounds():
    torch.manual_seed(0)
    loc, scale = torch.randn(64, 3) * 0.5, torch.rand(64, 3) * 0.8 + 0.05
    action = torch.rand(64, 3) * 1.9 - 0.95
    ours = TanhGaussian(loc.double(), scale.double()).log_prob(action.double())
    ref = _reference(loc.double(), scale.double()).log_prob(action.double())
    assert torch.allclose(ours, ref, atol=1e-8)


def test_log_prob_finite_with_finite_gradient_at_the_bounds():
    loc = torch.zeros(4, 2, requires_grad=True)
    scale = torch.full((4, 2), 0.3, requires_grad=True)
    action = torch.tensor([[1.0, -1.0], [0.9999, -0.9999], [1.0, 0.0], [-1.0, 0.5]])
    log_prob = TanhGaussian(loc, scale).log_prob(action)
    assert torch.isfinite(log_prob).all()
    log_prob.sum().backward()
    assert torch.isfinite(loc.grad).all() and torch.isfinite(scale.grad).all()
    assert loc.grad.abs().sum() > 0


def test_beyond_threshold_uses_the_average_tail_density():
    loc, scale = torch.tensor([[0.2]]), torch.tensor([[0.5]])
    edge = math.atanh(LOG_PROB_THRESHOLD)
    tail = 0.5 * math.erfc((edge - 0.2) / (0.5 * math.sqrt(2.0)))
    expected = math.log(tail) - math.log(1.0 - LOG_PROB_THRESHOLD)
    got = TanhGaussian(loc, scale).log_prob(torch.tensor([[1.0]]))
    assert got.item() == pytest.approx(expected, rel=1e-5)


def test_density_integrates_to_one():
    loc, scale = torch.tensor([[0.3]]), torch.tensor([[0.4]])
    grid = torch.linspace(-0.99999, 0.99999, 200001).unsqueeze(-1)
    dist = TanhGaussian(loc.expand(len(grid), 1), scale.expand(len(grid), 1))
    density = dist.log_prob(grid).exp()
    assert torch.trapezoid(density, grid.squeeze(-1)).item() == pytest.approx(1.0, abs=2e-3)


def test_rsample_is_reparameterised_and_in_bounds():
    loc = torch.zeros(1000, 2, requires_grad=True)
    dist = TanhGaussian(loc, torch.full((1000, 2), 2.0))
    sample = dist.rsample(torch.Generator().manual_seed(0))
    assert sample.abs().max() <= 1.0
    sample.sum().backward()
    assert loc.grad.abs().sum() > 0


def test_entropy_estimate_matches_monte_carlo():
    gen = torch.Generator().manual_seed(1)
    loc, scale = torch.full((20000, 2), 0.4), torch.full((20000, 2), 0.6)
    dist = TanhGaussian(loc, scale)
    estimate = dist.entropy_estimate(gen).mean()
    monte_carlo = -dist.log_prob(dist.rsample(gen)).mean()
    assert estimate.item() == pytest.approx(monte_carlo.item(), abs=0.03)


def test_mode_is_tanh_of_loc():
    loc = torch.tensor([[0.0, 2.0, -1.0]])
    assert torch.allclose(TanhGaussian(loc, torch.ones(1, 3)).mode(), torch.tanh(loc))
