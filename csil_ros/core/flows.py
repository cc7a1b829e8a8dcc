"""
Spline flows on [-1, 1] after a tanh-Gaussian (seed Appendix B.1): the distribution and its head.

a = T_L o ... o T_1(u), u = tanh(z), z ~ N(loc, scale^2): each T_l is a monotonic
rational-quadratic spline (Durkan et al. 2019) on [-1, 1], per action dimension, whose bin
widths, heights and knot derivatives are a linear map of the policy's features. The spline is
the identity outside [-1, 1] and, for zero parameters, inside it too (uniform bins, unit
derivatives), so zero-initialised maps make the flow the tanh-Gaussian itself, and for
stationary features whatever is not learnt stays at that identity.

The spline is zuko's MonotonicRQSTransform (bound 1 gives the domain, batched parameter tensors
the conditioning), reimplemented here with the same parametrisation and formulas, which
test_flows.py holds equal to zuko's: zuko fits, but on CPU its per-layer construction spends most
of a CSIL update in torch's softmax over the short bin axis (250 us for 512 x 3 x 8 values,
against 38 us for exp and sum) and its log-prob path searches every bin twice (inverse, then
the Jacobian at the pre-image). Here the knots of all layers are built in one pass and the
inverse gives its Jacobian from the same bin.
"""

import math

import torch
from torch import nn

SPLINE_BOUND = 1.0  # actions are normalised to [-1, 1]
MIN_SLOPE = 1e-3  # zuko's default: bin widths, heights and slopes stay within 1e-3 .. 1e3
_LOG_MIN_SLOPE = math.log(MIN_SLOPE)


def spline_parameter_count(bins: int) -> int:
    """Return the unconstrained parameters of one spline: K widths, K heights, K - 1 slopes."""
    return 3 * bins - 1


def _soft_clip(x: torch.Tensor, limit: float) -> torch.Tensor:
    return x / (1.0 + torch.abs(x / limit))


def _knot_positions(raw: torch.Tensor) -> torch.Tensor:
    # Softmax as exp / sum: the clip keeps |raw| below 3.5, so no max is subtracted.
    weights = torch.exp(_soft_clip(raw, -0.5 * _LOG_MIN_SLOPE))
    cumulative = torch.cumsum(weights, -1) / weights.sum(-1, keepdim=True)
    edges = nn.functional.pad(cumulative, (1, 0), value=0.0)
    return SPLINE_BOUND * (2.0 * edges - 1.0)


def spline_knots(params: torch.Tensor, bins: int) -> torch.Tensor:
    """Return knots (..., bins + 1, 3): x, y and derivative at each knot, end slopes 1."""
    k = bins
    slopes = torch.exp(nn.functional.pad(
        _soft_clip(params[..., 2 * k:], -_LOG_MIN_SLOPE), (1, 1), value=0.0))
    return torch.stack(
        (_knot_positions(params[..., :k]), _knot_positions(params[..., k:2 * k]), slopes), -1)


def _bin(knots: torch.Tensor, values: torch.Tensor, axis: int):
    """Return (inside, x0, x1, y0, y1, d0, d1) of the bin holding values along knot axis."""
    bins = knots.shape[-2] - 1
    k = (knots[..., axis] < values.unsqueeze(-1)).sum(-1) - 1
    inside = (k >= 0) & (k < bins)
    k = k.clamp(0, bins - 1)
    index = torch.stack((k, k + 1), -1).unsqueeze(-1).expand(*k.shape, 2, 3)
    lower, upper = torch.gather(knots, -2, index).unbind(-2)
    return (inside, *zip(lower.unbind(-1), upper.unbind(-1)))


def _log_slope(z, s, d0, d1) -> torch.Tensor:
    zz = z * (1.0 - z)
    denominator = s + (d0 + d1 - 2.0 * s) * zz
    numerator = s.square() * (2.0 * s * zz + d0 * (1.0 - z).square() + d1 * z.square())
    return torch.log(numerator) - 2.0 * torch.log(denominator)


def spline_forward(knots: torch.Tensor, x: torch.Tensor):
    """Return (T(x), log T'(x)) elementwise; the identity outside [-1, 1]."""
    inside, (x0, x1), (y0, y1), (d0, d1) = _bin(knots, x, 0)
    s = (y1 - y0) / (x1 - x0)
    z = inside * (x - x0) / (x1 - x0)
    zz = z * (1.0 - z)
    y = y0 + (y1 - y0) * (s * z.square() + d0 * zz) / (s + (d0 + d1 - 2.0 * s) * zz)
    return torch.where(inside, y, x), inside * _log_slope(z, s, d0, d1)


def spline_inverse(knots: torch.Tensor, y: torch.Tensor):
    """Return (T^-1(y), log T'(T^-1(y))) elementwise, the root of a quadratic per bin."""
    inside, (x0, x1), (y0, y1), (d0, d1) = _bin(knots, y, 1)
    s = (y1 - y0) / (x1 - x0)
    offset = inside * (y - y0)
    curvature = d0 + d1 - 2.0 * s
    a = (y1 - y0) * (s - d0) + offset * curvature
    b = (y1 - y0) * d0 - offset * curvature
    c = -s * offset
    # The root lies in [0, 1]; in float32 a narrow, steep bin (MLP-fed splines after a few
    # updates) rounds it just past 1, where the log-slope is NaN: a NaN coherent reward ended a
    # flow_mlp run in the node suite at update 12. Clamped, as the discriminant (>= 0 exactly).
    z = (2.0 * c / (-b - torch.sqrt((b.square() - 4.0 * a * c).clamp_min(0.0)))).clamp(0.0, 1.0)
    x = x0 + z * (x1 - x0)
    return torch.where(inside, x, y), inside * _log_slope(z, s, d0, d1)


class SplineFlow:
    """
    The distribution of T(u), u ~ base (a TanhGaussian); the event is the last axis.

    knots has shape (*batch, layers, action_dim, K + 1, 3) (spline_knots of the parameters).
    Exact log-likelihood by inverting the splines and the change of variables; samples are
    reparameterised through the base sample and the splines.
    """

    def __init__(self, base, knots: torch.Tensor):
        self.base, self.knots = base, knots
        # (sample, its log-prob) of the last rsample: the actor update asks for the
        # log-prob of the very tensor it sampled, which the forward pass already gives.
        self._last_sample = None

    @classmethod
    def from_parameters(cls, base, params: torch.Tensor, bins: int) -> 'SplineFlow':
        """Build from unconstrained parameters (*batch, layers, action_dim, 3 K - 1)."""
        return cls(base, spline_knots(params, bins))

    def __getitem__(self, index) -> 'SplineFlow':
        """Return the distribution of the indexed batch rows."""
        return SplineFlow(self.base[index], self.knots[index])

    def transform(self, u: torch.Tensor):
        """Return (T(u), sum over layers and dimensions of log |dT/du|)."""
        ladj = torch.zeros_like(u)
        for layer in self.knots.unbind(-4):
            u, step = spline_forward(layer, u)
            ladj = ladj + step
        return u, ladj.sum(-1)

    def inverse(self, action: torch.Tensor):
        """Return (T^-1(a), sum of log |dT/du| at the pre-images)."""
        ladj = torch.zeros_like(action)
        for layer in reversed(self.knots.unbind(-4)):
            action, step = spline_inverse(layer, action)
            ladj = ladj + step
        return action, ladj.sum(-1)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """Return log q(a) = log q_base(T^-1(a)) - log |det dT/du|, summed over dimensions."""
        if self._last_sample is not None and action is self._last_sample[0]:
            return self._last_sample[1]
        u, ladj = self.inverse(action)
        return self.base.log_prob(u) - ladj

    def rsample(self, generator: torch.Generator = None) -> torch.Tensor:
        """Draw a reparameterised sample T(tanh(loc + scale * eps))."""
        u = self.base.rsample(generator)
        action, ladj = self.transform(u)
        self._last_sample = (action, self.base.log_prob(u) - ladj)
        return action

    def mode(self) -> torch.Tensor:
        """Return the deterministic action T(tanh(loc)) (the flow image of the latent mode)."""
        return self.transform(self.base.mode())[0]

    def entropy_estimate(self, generator: torch.Generator = None) -> torch.Tensor:
        """Return a one-sample entropy estimate -log q(a), a ~ q."""
        return -self.log_prob(self.rsample(generator))


class SplineParameters(nn.Module):
    """
    Linear map of features to the parameters of every spline, zero-initialised (the identity).

    Without a bias the parameters vanish wherever the features carry nothing learnt, which is
    what keeps the stationary flow at its prior away from the data.
    """

    def __init__(self, in_features: int, action_dim: int, layers: int, bins: int,
                 bias: bool):
        super().__init__()
        self.shape = (layers, action_dim, spline_parameter_count(bins))
        self.linear = nn.Linear(in_features, layers * action_dim * self.shape[-1], bias=bias)
        nn.init.zeros_(self.linear.weight)
        if bias:
            nn.init.zeros_(self.linear.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Return parameters of shape (*batch, layers, action_dim, 3 K - 1)."""
        return self.linear(features).view(*features.shape[:-1], *self.shape)


def likelihood_bc_loss(dist, action: torch.Tensor, mode_weight: float = 0.0):
    """
    Return a flow policy's BC loss: mean(-log q(a|s)) + mode_weight * mean((mode - a)^2).

    The likelihood alone is the seed's (Algorithm 1, first line). The faithful loss (squared
    error of tanh(loc) plus the likelihood of a stop-gradient distribution) does not carry over:
    the mean path of a flow is not tanh(loc), and a flow fitted by squared error alone collapses
    its multimodality onto a mean. The mode term (BCConfig.flow_mode_weight) keeps the density
    free but pulls the deterministic action T(tanh(loc)) onto the data; at 0, bc_mse is reported
    for comparison with the Gaussian policies and not trained.
    """
    nll = -dist.log_prob(action).mean()
    with torch.set_grad_enabled(torch.is_grad_enabled() and mode_weight > 0.0):
        mse = (dist.mode() - action).square().mean()
    return nll + mode_weight * mse, {'bc_mse': mse.detach(), 'bc_nll': nll.detach()}
