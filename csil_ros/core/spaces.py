"""
Action spaces: physical bounds mapped to the policy's [-1, 1]^d, and the uniform prior.

CSIL (csil-implementation.md, "Spaces") assumes actions rescaled to [-1, 1]^d with a uniform prior,
log p(a) = -d log 2; the coherent temperature is alpha = 1 / d.
"""

from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class ActionBounds:
    """Per-dimension physical action limits and the affine map to and from [-1, 1]."""

    low: tuple  # physical lower bound per action dimension
    high: tuple  # physical upper bound per action dimension

    def __post_init__(self):
        low = np.asarray(self.low, dtype=np.float64)
        high = np.asarray(self.high, dtype=np.float64)
        if low.ndim != 1 or low.shape != high.shape or low.size == 0:
            raise ValueError(
                f'action bounds need two equal-length 1-D lists, got {self.low!r} and '
                f'{self.high!r}')
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError(f'action bounds must be finite, got {self.low!r}, {self.high!r}')
        if np.any(high <= low):
            bad = [int(i) for i in np.nonzero(high <= low)[0]]
            raise ValueError(f'action bounds need low < high; violated at dimensions {bad}')
        object.__setattr__(self, 'low', tuple(float(x) for x in low))
        object.__setattr__(self, 'high', tuple(float(x) for x in high))

    @property
    def dim(self) -> int:
        """Return the number of action dimensions."""
        return len(self.low)

    def _arrays(self):
        return np.asarray(self.low), np.asarray(self.high)

    def to_unit(self, action):
        """Map a physical action to [-1, 1] (clipped: out-of-bounds commands saturate)."""
        low, high = self._arrays()
        unit = 2.0 * (np.asarray(action, dtype=np.float64) - low) / (high - low) - 1.0
        return np.clip(unit, -1.0, 1.0)

    def from_unit(self, unit):
        """Map a policy action in [-1, 1] to physical units (clipped to the bounds first)."""
        low, high = self._arrays()
        unit = np.clip(np.asarray(unit, dtype=np.float64), -1.0, 1.0)
        return low + 0.5 * (unit + 1.0) * (high - low)


def uniform_prior_log_prob(action_dim: int) -> float:
    """Return log p(a) of the uniform prior on [-1, 1]^d: -d log 2."""
    if action_dim < 1:
        raise ValueError(f'action_dim must be >= 1, got {action_dim}')
    return -action_dim * math.log(2.0)


def coherent_alpha(action_dim: int) -> float:
    """
    Return CSIL's reward temperature alpha = 1 / d.

    The authors' code: "normalizes reward values -- do not change" (csil-implementation.md).
    """
    if action_dim < 1:
        raise ValueError(f'action_dim must be >= 1, got {action_dim}')
    return 1.0 / action_dim


def max_coherent_reward(variance_floor: float) -> float:
    """
    Return CSIL's bound on a step's coherent reward, -log(variance_floor) / 2 + log 2.

    The authors' MAX_REWARD (sil/config.py) for the HetStat variance floor; V(s') is clipped
    at it over (1 - gamma).
    """
    if not variance_floor > 0.0:
        raise ValueError(f'variance_floor must be > 0, got {variance_floor}')
    return -0.5 * math.log(variance_floor) + math.log(2.0)


def check_refinement_temperature(beta: float, alpha: float) -> float:
    """Validate the KL-to-BC weight beta of the finetuning phase: 0 <= beta < alpha."""
    if not (0.0 <= beta < alpha):
        raise ValueError(
            f'CSIL needs 0 <= beta < alpha for the refinement temperature; got beta={beta}, '
            f'alpha={alpha} (alpha = 1/action_dim)')
    return beta
