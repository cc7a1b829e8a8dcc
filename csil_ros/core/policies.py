"""
Policies: CSIL's stationary HetStat tanh-Gaussian, SAC's heteroscedastic MLP, and spline flows.

A policy is a model, not an algorithm: the same class serves as the actor being finetuned, the
reward model and the frozen BC reference. Each maps observations to a distribution with
log_prob, rsample, mode and row indexing (TanhGaussian, or SplineFlow for the flow kinds), and
has bc_loss(obs, action, config) -> (loss, metrics) for Phase 1 (config: BCConfig).
"""

import math

from csil_ros.core import losses
from csil_ros.core.config import BCConfig, PolicyConfig
from csil_ros.core.distributions import TanhGaussian
from csil_ros.core.flow_matching import flow_matching_loss, FlowMatchingDistribution
from csil_ros.core.flows import likelihood_bc_loss, SplineFlow, SplineParameters
from csil_ros.core.normalization import ObservationNormalizer
import torch
from torch import nn

_PI = math.pi
_QUARTER_PI = math.pi / 4.0
_HALF_PI = math.pi / 2.0
TRIANGLE_SCALE = 1.1107207345  # pi / (2 sqrt 2)


def _triangle(x: torch.Tensor) -> torch.Tensor:
    # tri(x) = (x - pi z)(-1)^z, z = floor(x/pi + 1/2) (sil/networks.py), written as
    # pi/2 - |((x + pi/2) mod 2pi) - pi|: the same wave in five elementwise passes, not nine.
    return _HALF_PI - torch.abs(torch.remainder(x + _HALF_PI, 2.0 * _PI) - _PI)


def triangle_activation(x: torch.Tensor) -> torch.Tensor:
    """Return the triangle wave scaled by pi / (2 sqrt 2) to match sin's second moment."""
    return TRIANGLE_SCALE * _triangle(x)


def periodic_relu_activation(x: torch.Tensor) -> torch.Tensor:
    """Return the periodic ReLU (pi/4)(tri(x) + tri(x + pi/2)) of Meronen et al."""
    return (_triangle(x) + _triangle(x + 0.5 * _PI)) * _QUARTER_PI


def sin_cos_activation(x: torch.Tensor) -> torch.Tensor:
    """Return sin(x) + cos(x): with the +-pi/4 phases, exact random Fourier features."""
    return torch.sin(x) + torch.cos(x)


ACTIVATIONS = {
    'triangle': triangle_activation,
    'sin_cos': sin_cos_activation,
    'periodic_relu': periodic_relu_activation,
}


def _mlp(in_dim: int, sizes) -> nn.Sequential:
    """ELU after every layer, orthogonal weights, zero biases (Acme's MLP, activate_final)."""
    layers = []
    for size in sizes:
        linear = nn.Linear(in_dim, size)
        nn.init.orthogonal_(linear.weight)
        nn.init.zeros_(linear.bias)
        layers += [linear, nn.ELU()]
        in_dim = size
    return nn.Sequential(*layers)


class HetStatPolicy(nn.Module):
    """
    Stationary heteroscedastic tanh-Gaussian (seed Eq. 4; Watson et al. 2023).

    Mean and variance are linear and quadratic forms of stationary periodic features, both zero
    or prior-valued at initialisation and away from the data, so the policy returns to the
    prior out of distribution (seed Definition 1, Figure 2).
    """

    def __init__(self, obs_dim: int, action_dim: int, config: PolicyConfig):
        super().__init__()
        self.obs_dim, self.action_dim, self.config = obs_dim, action_dim, config
        self.normalizer = ObservationNormalizer(obs_dim)
        self.torso = _mlp(obs_dim, tuple(config.hidden_sizes) + (config.bottleneck,))
        half = config.num_features // 2
        self.log_lengthscales = nn.Parameter(
            torch.full((config.bottleneck,), config.log_lengthscale_init))
        # The theory fixes these; the authors train them (less underfitting, still stationary).
        self.random_weights = nn.Parameter(torch.randn(config.bottleneck, half))
        self.loc_weights = nn.Parameter(torch.zeros(config.num_features, action_dim))
        # Per action dimension a lower-triangular square root of the weight covariance, stored
        # dense and masked (the reference packs it; same function, simpler indexing). Zeros give
        # the identity after exponentiating the diagonal.
        n = config.num_features
        self.scale_tril_raw = nn.Parameter(torch.zeros(action_dim, n, n))
        self.register_buffer(
            '_strict_lower', torch.tril(torch.ones(n, n), diagonal=-1), persistent=False)
        self._activation = ACTIVATIONS[config.activation]
        self._prior_std = math.sqrt(config.prior_variance)
        self._feature_norm = 1.0 / math.sqrt(config.num_features)
        # Compute precision of the variance GEMM, the dominant cost (a setting of the machine,
        # not of the architecture: set_variance_dtype, not PolicyConfig).
        self.variance_dtype = torch.float32

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the stationary features f(s) of size num_features."""
        return self.periodic_features(self.torso(self.normalizer(obs)))

    def periodic_features(self, h: torch.Tensor) -> torch.Tensor:
        """Return the stationary features of a torso output h (bottleneck wide)."""
        wx = (h * torch.exp(self.log_lengthscales)) @ self.random_weights
        # Both phases in one activation call: half the elementwise passes.
        phases = torch.cat((wx + _QUARTER_PI, wx - _QUARTER_PI), dim=-1)
        return self._activation(phases) * self._feature_norm

    def scale_tril(self) -> torch.Tensor:
        """Return L_d (action_dim, n, n): strictly lower part plus exponentiated diagonal."""
        raw = self.scale_tril_raw
        return raw * self._strict_lower + torch.diag_embed(torch.exp(torch.diagonal(raw, 0, 1, 2)))

    def variance(self, f: torch.Tensor) -> torch.Tensor:
        """Return var_d = ||L_d^T f||^2 for every action dimension, as one GEMM."""
        n, d = self.config.num_features, self.action_dim
        # (n, d*n): column block j holds L_j, so f @ L_all gives every f^T L_j at once.
        l_all = self.scale_tril().permute(1, 0, 2).reshape(n, d * n)
        if self.variance_dtype != f.dtype:
            # bf16 inputs with fp32 accumulation (AMX / AVX512-BF16 on CPU, tensor cores on
            # GPU); the squared norm is then taken in fp32.
            projected = (f.to(self.variance_dtype) @ l_all.to(self.variance_dtype)).float()
        else:
            projected = f @ l_all
        return torch.linalg.vector_norm(projected.view(*f.shape[:-1], d, n), dim=-1).square()

    def _head(self, f_loc: torch.Tensor, f_var: torch.Tensor) -> TanhGaussian:
        loc = f_loc @ self.loc_weights
        scale = self._prior_std * torch.tanh(
            torch.sqrt(self.config.variance_floor + self.variance(f_var)))
        return TanhGaussian(loc, scale)

    def forward(self, obs: torch.Tensor) -> TanhGaussian:
        """Return the action distribution q(a|s)."""
        f = self.features(obs)
        return self._head(f, f)

    def faithful(self, obs: torch.Tensor):
        """
        Return (loc, q_cut) for the faithful BC loss.

        The squared error on tanh(loc) trains the mean path; q_cut has a stop-gradient mean and
        stop-gradient features, so its likelihood trains only the variance (sil/networks.py).
        """
        f = self.features(obs)
        loc = f @ self.loc_weights
        cut_scale = self._prior_std * torch.tanh(
            torch.sqrt(self.config.variance_floor + self.variance(f.detach())))
        return loc, TanhGaussian(loc.detach(), cut_scale)

    def bc_loss(self, obs: torch.Tensor, action: torch.Tensor, config: BCConfig = None):
        """Return the faithful BC loss and its metrics (csil-implementation.md, Phase 1)."""
        return losses.faithful_bc_loss(*self.faithful(obs), action)


class MLPPolicy(nn.Module):
    """SAC's heteroscedastic tanh-Gaussian MLP, log-std squashed into [min, max] (ablation)."""

    def __init__(self, obs_dim: int, action_dim: int, config: PolicyConfig):
        super().__init__()
        self.obs_dim, self.action_dim, self.config = obs_dim, action_dim, config
        self.normalizer = ObservationNormalizer(obs_dim)
        self.torso = _mlp(obs_dim, config.hidden_sizes)
        width = config.hidden_sizes[-1]
        self.loc_layer = nn.Linear(width, action_dim)
        self.log_scale_layer = nn.Linear(width, action_dim)
        for layer in (self.loc_layer, self.log_scale_layer):
            nn.init.orthogonal_(layer.weight)
            nn.init.zeros_(layer.bias)

    def _scale(self, h: torch.Tensor) -> torch.Tensor:
        lo, hi = self.config.mlp_log_std_min, self.config.mlp_log_std_max
        unit = 0.5 * (torch.tanh(self.log_scale_layer(h)) + 1.0)
        return math.sqrt(self.config.variance_floor) + torch.exp(lo + (hi - lo) * unit)

    def forward(self, obs: torch.Tensor) -> TanhGaussian:
        """Return the action distribution q(a|s)."""
        h = self.torso(self.normalizer(obs))
        return TanhGaussian(self.loc_layer(h), self._scale(h))

    def faithful(self, obs: torch.Tensor):
        """Return (loc, q_cut): stop-gradient mean and torso features for the variance."""
        h = self.torso(self.normalizer(obs))
        loc = self.loc_layer(h)
        return loc, TanhGaussian(loc.detach(), self._scale(h.detach()))

    def bc_loss(self, obs: torch.Tensor, action: torch.Tensor, config: BCConfig = None):
        """Return the faithful BC loss and its metrics, as for HetStat (no weights to set)."""
        return losses.faithful_bc_loss(*self.faithful(obs), action)


class StationaryFlowPolicy(HetStatPolicy):
    """
    HetStat latent, tanh, then spline flows fed by the stationary features (seed B.1).

    The spline parameters are P f(s) with P zero-initialised and no bias, like the HetStat mean
    W_loc f(s): at initialisation and wherever f(s) carries nothing learnt the flow is the
    identity and the policy is the HetStat policy, which itself returns to the prior.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: PolicyConfig):
        super().__init__(obs_dim, action_dim, config)
        self.spline_head = SplineParameters(config.num_features, action_dim,
                                            config.flow_layers, config.flow_bins, bias=False)

    def forward(self, obs: torch.Tensor) -> SplineFlow:
        """Return the action distribution q(a|s)."""
        f = self.features(obs)
        return SplineFlow.from_parameters(self._head(f, f), self.spline_head(f),
                                          self.config.flow_bins)

    def bc_loss(self, obs: torch.Tensor, action: torch.Tensor, config: BCConfig = None):
        """Return the likelihood BC loss, plus config.flow_mode_weight x the mode's error."""
        config = config or BCConfig()
        return likelihood_bc_loss(self(obs), action, config.flow_mode_weight)


class FlowMLPPolicy(MLPPolicy):
    """The non-stationary contrast: SAC's MLP latent, splines fed by the same MLP features."""

    def __init__(self, obs_dim: int, action_dim: int, config: PolicyConfig):
        super().__init__(obs_dim, action_dim, config)
        self.spline_head = SplineParameters(config.hidden_sizes[-1], action_dim,
                                            config.flow_layers, config.flow_bins, bias=True)

    def forward(self, obs: torch.Tensor) -> SplineFlow:
        """Return the action distribution q(a|s)."""
        h = self.torso(self.normalizer(obs))
        base = TanhGaussian(self.loc_layer(h), self._scale(h))
        return SplineFlow.from_parameters(base, self.spline_head(h), self.config.flow_bins)

    def bc_loss(self, obs: torch.Tensor, action: torch.Tensor, config: BCConfig = None):
        """Return the likelihood BC loss, plus config.flow_mode_weight x the mode's error."""
        config = config or BCConfig()
        return likelihood_bc_loss(self(obs), action, config.flow_mode_weight)


class FlowMatchingPolicy(nn.Module):
    """
    Flow matching in the pre-tanh space (flow_matching.py): v(s, z, t) from an MLP on [s, z, t].

    Stationary (kind 'flow_matching'): v = W_v f(s, z, t) with HetStat's periodic features of
    the torso output and W_v zero-initialised, so v vanishes at initialisation and away from the
    data and the policy returns to the tanh-Gaussian prior there (seed B.2). Kind
    'flow_matching_mlp': a zero-initialised linear head on the plain torso, for contrast.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: PolicyConfig):
        super().__init__()
        self.obs_dim, self.action_dim, self.config = obs_dim, action_dim, config
        self.stationary = config.kind == 'flow_matching'
        self.normalizer = ObservationNormalizer(obs_dim)
        width, rest = config.hidden_sizes[0], tuple(config.hidden_sizes[1:])
        # The first layer on [s, z, t] split in two: the state part once per state, the
        # (z, t) part at every ODE step.
        self.state_layer = nn.Linear(obs_dim, width)
        self.latent_layer = nn.Linear(action_dim + 1, width, bias=False)
        for layer in (self.state_layer, self.latent_layer):
            nn.init.orthogonal_(layer.weight)
        nn.init.zeros_(self.state_layer.bias)
        if self.stationary:
            self.torso = _mlp(width, rest + (config.bottleneck,))
            self.log_lengthscales = nn.Parameter(
                torch.full((config.bottleneck,), config.log_lengthscale_init))
            self.random_weights = nn.Parameter(
                torch.randn(config.bottleneck, config.num_features // 2))
            self.velocity_weights = nn.Parameter(torch.zeros(config.num_features, action_dim))
            self._activation = ACTIVATIONS[config.activation]
            self._feature_norm = 1.0 / math.sqrt(config.num_features)
        else:
            self.torso = _mlp(width, rest)
            self.velocity_layer = nn.Linear(config.hidden_sizes[-1], action_dim)
            nn.init.zeros_(self.velocity_layer.weight)
            nn.init.zeros_(self.velocity_layer.bias)
        self._prior_std = math.sqrt(config.prior_variance)

    periodic_features = HetStatPolicy.periodic_features

    def velocity(self, context: torch.Tensor, z: torch.Tensor, t: torch.Tensor):
        """Return dz/dt at pre-tanh actions z and times t (shape (..., 1)) given the context."""
        h = self.torso(nn.functional.elu(context + self.latent_layer(torch.cat((z, t), -1))))
        if self.stationary:
            return self.periodic_features(h) @ self.velocity_weights
        return self.velocity_layer(h)

    def context(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the state part of the velocity network's first layer."""
        return self.state_layer(self.normalizer(obs))

    def forward(self, obs: torch.Tensor) -> FlowMatchingDistribution:
        """Return the action distribution q(a|s)."""
        trainable = any(p.requires_grad for p in self.parameters())
        return FlowMatchingDistribution(self.velocity, self.context(obs), self.action_dim,
                                        self.config.flow_matching_steps, self._prior_std,
                                        trainable)

    def bc_loss(self, obs: torch.Tensor, action: torch.Tensor, config: BCConfig = None):
        """Return the conditional flow-matching loss (not the likelihood; no weights to set)."""
        return flow_matching_loss(self.velocity, self.context(obs), action, self._prior_std)


POLICY_CLASSES = {'hetstat': HetStatPolicy, 'mlp': MLPPolicy, 'flow': StationaryFlowPolicy,
                  'flow_mlp': FlowMLPPolicy, 'flow_matching': FlowMatchingPolicy,
                  'flow_matching_mlp': FlowMatchingPolicy}


def build_policy(obs_dim: int, action_dim: int, config: PolicyConfig) -> nn.Module:
    """Construct the policy class that config.kind names."""
    if obs_dim < 1 or action_dim < 1:
        raise ValueError(f'obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}')
    return POLICY_CLASSES[config.kind](obs_dim, action_dim, config)
