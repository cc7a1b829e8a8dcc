"""
Observation normalisation stored inside the networks, so it travels with the saved policy.

The reference code does not normalise observations (csil-implementation.md); we do, because robot
observations mix radians, metres and m/s, and we keep the statistics as buffers of the policy so
that what was trained on is what is served.
"""

import numpy as np
import torch
from torch import nn

STD_FLOOR = 1e-3  # dimensions that never vary in the demos are centred, not blown up


class ObservationNormalizer(nn.Module):
    """y = (x - mean) / std with fixed statistics (buffers, saved with the weights)."""

    def __init__(self, obs_dim: int):
        super().__init__()
        self.register_buffer('mean', torch.zeros(obs_dim))
        self.register_buffer('std', torch.ones(obs_dim))

    def set_statistics(self, mean, std):
        """Copy statistics in, flooring the standard deviation."""
        mean = torch.as_tensor(np.asarray(mean), dtype=self.mean.dtype)
        std = torch.as_tensor(np.asarray(std), dtype=self.std.dtype)
        if mean.shape != self.mean.shape or std.shape != self.std.shape:
            raise ValueError(
                f'normalisation statistics of shape {tuple(mean.shape)} do not match the '
                f'observation size {tuple(self.mean.shape)}')
        self.mean.copy_(mean)
        self.std.copy_(std.clamp_min(STD_FLOOR))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalise a batch of observations."""
        return (obs - self.mean) / self.std
