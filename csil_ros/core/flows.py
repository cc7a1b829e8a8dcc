"""
Spline flows on [-1, 1] after a tanh-Gaussian (seed Appendix B.1): the distribution and its head.

a = T_L o ... o T_1(u), u = tanh(z), z ~ N(loc, scale^2): each T_l is a monotonic
rational-quadratic spline (Durkan et al. 2019) on [-1, 1], per action dimension, whose bin
widths, heights and knot derivatives are a linear map of the policy's features. zuko's
MonotonicRQSTransform is that spline: it takes batched parameter tensors (one spline per row
and dimension, so conditioning is just the parameters' batch shape), its bound argument sets the
domain [-B, B] (B = 1 here), it is the identity outside it and, for zero parameters, inside it
too (uniform bins, unit derivatives). So zero-initialised maps make the flow the tanh-Gaussian
itself, and for stationary features whatever is not learnt stays at that identity.
"""

import torch
from torch import nn
from zuko.transforms import MonotonicRQSTransform

SPLINE_BOUND = 1.0  # actions are normalised to [-1, 1]


def spline_parameter_count(bins: int) -> int:
    """Return the unconstrained parameters of one spline: K widths, K heights, K - 1 slopes."""
    return 3 * bins - 1


class SplineFlow:
    """
    The distribution of T(u), u ~ base (a TanhGaussian); the event is the last axis.

    params has shape (*batch, layers, action_dim, 3 K - 1). Exact log-likelihood by inverting the
    splines (closed form, a quadratic per bin) and the change of variables; samples are
    reparameterised through the base sample and the splines.
    """

    def __init__(self, base, params: torch.Tensor, bins: int):
        self.base, self.params, self.bins = base, params, bins
        k = bins
        self._splines = [
            MonotonicRQSTransform(p[..., :k], p[..., k:2 * k], p[..., 2 * k:],
                                  bound=SPLINE_BOUND)
            for p in params.unbind(-3)]
        # (sample, its log-prob) of the last rsample: the actor update asks for the
        # log-prob of the very tensor it sampled, which the forward pass already gives.
        self._last_sample = None

    def __getitem__(self, index) -> 'SplineFlow':
        """Return the distribution of the indexed batch rows."""
        return SplineFlow(self.base[index], self.params[index], self.bins)

    def transform(self, u: torch.Tensor):
        """Return (T(u), sum over layers and dimensions of log |dT/du|)."""
        ladj = torch.zeros_like(u)
        for spline in self._splines:
            u, step = spline.call_and_ladj(u)
            ladj = ladj + step
        return u, ladj.sum(-1)

    def inverse(self, action: torch.Tensor):
        """Return (T^-1(a), sum of log |dT/du| at the pre-images)."""
        ladj = torch.zeros_like(action)
        x = action
        for spline in reversed(self._splines):
            x = spline.inv(x)
            ladj = ladj + spline.call_and_ladj(x)[1]
        return x, ladj.sum(-1)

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


def likelihood_bc_loss(dist, action: torch.Tensor):
    """
    Return the BC loss of a flow policy: mean(-log q(a|s)) (seed Algorithm 1, first line).

    The faithful loss (squared error of tanh(loc) plus the likelihood of a stop-gradient
    distribution) does not carry over: the mean path of a flow is not tanh(loc), and a flow
    fitted by squared error collapses its multimodality onto a mean. bc_mse of the mode is
    reported for comparison with the Gaussian policies, not trained.
    """
    nll = -dist.log_prob(action).mean()
    with torch.no_grad():
        mse = (dist.mode() - action).square().mean()
    return nll, {'bc_mse': mse, 'bc_nll': nll.detach()}
