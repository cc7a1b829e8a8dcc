"""
Tanh-squashed diagonal Gaussian with the log-probability clipping of Acme.

Acme's TanhTransformedDistribution (the authors' policy head) clips |a| to 0.999 and gives
actions beyond it the average density of the Gaussian tail mass mapped there, so log-probs stay
finite and differentiable at the action limits.
"""

import math

import torch
from torch.special import log_ndtr

LOG_PROB_THRESHOLD = 0.999
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _log_one_minus_tanh_sq(z: torch.Tensor) -> torch.Tensor:
    # log(1 - tanh(z)^2) = 2 (log 2 - z - softplus(-2z)), stable for large |z|.
    return 2.0 * (math.log(2.0) - z - torch.nn.functional.softplus(-2.0 * z))


class TanhGaussian:
    """Independent tanh(N(loc, scale^2)) per action dimension; the event is the last axis."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor):
        self.loc = loc
        self.scale = scale

    def __getitem__(self, index) -> 'TanhGaussian':
        """Return the distribution of the indexed batch rows."""
        return TanhGaussian(self.loc[index], self.scale[index])

    def _gaussian_log_prob(self, z: torch.Tensor) -> torch.Tensor:
        return -0.5 * ((z - self.loc) / self.scale) ** 2 - torch.log(self.scale) - _LOG_SQRT_2PI

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """Return log q(a) summed over the action dimensions, with the 0.999 clipping."""
        t = LOG_PROB_THRESHOLD
        clipped = action.clamp(-t, t)
        z = torch.atanh(clipped)
        inner = self._gaussian_log_prob(z) - _log_one_minus_tanh_sq(z)
        edge = math.atanh(t)
        log_eps = math.log(1.0 - t)
        # Tail masses beyond +-atanh(0.999), spread over the action interval of width 1 - t.
        left = log_ndtr((-edge - self.loc) / self.scale) - log_eps
        right = log_ndtr(-(edge - self.loc) / self.scale) - log_eps
        per_dim = torch.where(action <= -t, left, torch.where(action >= t, right, inner))
        return per_dim.sum(-1)

    def rsample(self, generator: torch.Generator = None) -> torch.Tensor:
        """Draw a reparameterised sample tanh(loc + scale * eps)."""
        eps = torch.randn(
            self.loc.shape, generator=generator, device=self.loc.device, dtype=self.loc.dtype)
        return torch.tanh(self.loc + self.scale * eps)

    def mode(self) -> torch.Tensor:
        """Return the deterministic action tanh(loc) used for evaluation."""
        return torch.tanh(self.loc)

    def entropy_estimate(self, generator: torch.Generator = None) -> torch.Tensor:
        """Return a one-sample entropy estimate: Gaussian entropy plus E[log |da/dz|]."""
        eps = torch.randn(
            self.loc.shape, generator=generator, device=self.loc.device, dtype=self.loc.dtype)
        z = self.loc + self.scale * eps
        gaussian = 0.5 + _LOG_SQRT_2PI + torch.log(self.scale)
        return (gaussian + _log_one_minus_tanh_sq(z)).sum(-1)
