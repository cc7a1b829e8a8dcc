"""Policy numerics: HetStat at initialisation, its fused variance, bf16, the floor, activations."""

import dataclasses
import math

from core_fixtures import ACTION_DIM, OBS_DIM, random_demos, small_config
from csil_ros.core.config import MIN_VAR, PolicyConfig
from csil_ros.core.learning import Learner
from csil_ros.core.policies import (build_policy, periodic_relu_activation, sin_cos_activation,
                                    triangle_activation)
from csil_ros.core.runtime import native_bf16_matmul
from csil_ros.core.serialization import policy_from_bytes, policy_to_bytes
from csil_ros.core.spaces import max_coherent_reward
import pytest
import torch


def test_hetstat_at_initialisation_is_the_same_everywhere():
    torch.manual_seed(0)
    policy = build_policy(5, 3, PolicyConfig())
    obs = torch.cat((torch.randn(8, 5), 100 * torch.randn(8, 5)))
    with torch.no_grad():
        dist = policy(obs)
    assert torch.all(dist.loc == 0), 'zero-initialised mean weights give a zero mean'
    # exp(-5) input scaling keeps even |s| ~ 100 near the common prior-level scale.
    assert torch.allclose(dist.scale, dist.scale[0].expand_as(dist.scale), atol=0.02)


def test_fused_variance_equals_per_dimension_quadratic_forms():
    torch.manual_seed(1)
    policy = build_policy(4, 2, PolicyConfig(num_features=16, hidden_sizes=(8,)))
    with torch.no_grad():
        policy.scale_tril_raw.normal_(0.0, 0.3)
    f = torch.randn(7, 16)
    tril = policy.scale_tril()
    expected = torch.stack([((f @ tril[d]) ** 2).sum(-1) for d in range(2)], dim=-1)
    assert torch.allclose(policy.variance(f), expected, rtol=1e-5)
    assert torch.all(torch.triu(tril[0], diagonal=1) == 0), 'L_d is lower triangular'


def test_bf16_variance_stays_close_to_float32():
    torch.manual_seed(2)
    policy = build_policy(6, 3, PolicyConfig())
    with torch.no_grad():
        policy.scale_tril_raw.normal_(0.0, 0.05)
        policy.loc_weights.normal_(0.0, 0.5)
    obs, action = torch.randn(256, 6), torch.rand(256, 3) * 1.8 - 0.9
    with torch.no_grad():
        exact = policy(obs)
        policy.variance_dtype = torch.bfloat16
        fast = policy(obs)
    assert torch.allclose(fast.scale, exact.scale, rtol=1e-2)
    assert (fast.log_prob(action) - exact.log_prob(action)).abs().max() < 0.05


def test_the_learner_computes_the_variance_in_float32_unless_asked():
    """bf16 kernels round differently per CPU instruction set; float32 runs reproduce anywhere."""
    cpu = torch.device('cpu')
    precisions = {'float32': torch.float32, 'bfloat16': torch.bfloat16,
                  'auto': torch.bfloat16 if native_bf16_matmul(cpu) else torch.float32}
    assert small_config().variance_precision == 'float32'
    for setting, dtype in precisions.items():
        config = dataclasses.replace(small_config(), variance_precision=setting)
        learner = Learner(OBS_DIM, ACTION_DIM, config, random_demos())
        assert learner.policy.variance_dtype == dtype


@pytest.mark.parametrize('kind', ['hetstat', 'mlp'])
def test_the_variance_floor_bounds_the_std_from_below_and_travels_with_the_weights(kind):
    floor = 0.01
    lowest = math.sqrt(0.75) * math.tanh(math.sqrt(floor)) if kind == 'hetstat' else 0.1
    obs = torch.randn(512, 6)
    scales = {}
    for variance_floor in (MIN_VAR, floor):
        torch.manual_seed(3)
        policy = build_policy(6, 3, PolicyConfig(kind=kind, variance_floor=variance_floor))
        with torch.no_grad():  # the std at its lowest: the variance term or log-std ~ 0
            if kind == 'hetstat':
                policy.scale_tril_raw.copy_(torch.diag_embed(torch.full((3, 256), -20.0)))
            else:
                policy.log_scale_layer.bias.fill_(-100.0)
            scales[variance_floor] = policy(obs).scale
    assert scales[MIN_VAR].min() < 0.5 * lowest, 'the reference floor lets the std go lower'
    assert scales[floor].min() >= lowest - 1e-6
    assert scales[floor].min() < 1.5 * lowest
    restored, _ = policy_from_bytes(policy_to_bytes(policy, 1, 0))
    assert restored.config.variance_floor == floor
    assert torch.equal(restored(obs).scale, scales[floor])


def test_the_value_bound_follows_the_variance_floor():
    assert max_coherent_reward(MIN_VAR) == pytest.approx(6.45, abs=0.01)  # the reference's
    assert max_coherent_reward(0.01) == pytest.approx(-0.5 * math.log(0.01) + math.log(2))
    config = dataclasses.replace(small_config(), policy=PolicyConfig(
        hidden_sizes=(32, 32), num_features=32, variance_floor=0.01))
    learner = Learner(OBS_DIM, ACTION_DIM, config, random_demos())
    assert learner.settings.max_value == pytest.approx(max_coherent_reward(0.01) / 0.01)
    for bad in (0.0, -1e-3, 0.75, float('nan')):
        with pytest.raises(ValueError, match='variance_floor'):
            PolicyConfig(variance_floor=bad)


@pytest.mark.parametrize('activation', [triangle_activation, sin_cos_activation,
                                        periodic_relu_activation])
def test_periodic_activations_are_periodic_and_bounded(activation):
    x = torch.linspace(-20, 20, 4001)
    assert torch.allclose(activation(x), activation(x + 2 * math.pi), atol=1e-4)
    assert activation(x).abs().max() < 2.0


def test_triangle_matches_its_definition():
    x = torch.tensor([0.0, 0.5, math.pi / 2, math.pi, 3 * math.pi / 2, -1.0])
    tri = torch.tensor([0.0, 0.5, math.pi / 2, 0.0, -math.pi / 2, -1.0])
    assert torch.allclose(triangle_activation(x), 1.1107207345 * tri, atol=1e-6)
