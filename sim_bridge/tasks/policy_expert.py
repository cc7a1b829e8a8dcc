"""An expert that is a trained policy (the SAC locomotion experts), acting deterministically."""

from csil_ros.core.serialization import policy_from_bytes
import numpy as np
import torch


class PolicyExpert:
    """Deterministic (mode) actions of a serialised csil_ros policy; reset() is a no-op."""

    def __init__(self, policy_bytes: bytes):
        """Load the policy; malformed bytes raise PolicyFormatError."""
        self.policy, self.info = policy_from_bytes(policy_bytes)

    def reset(self, rng=None):
        """Start an episode (the policy is stateless and deterministic)."""

    @torch.no_grad()
    def act(self, obs) -> np.ndarray:
        """Return the policy's mode for one observation."""
        obs = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        return self.policy(obs).mode().numpy()
