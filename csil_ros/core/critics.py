"""The state-action critic of the reference code, optionally twinned."""

from csil_ros.core.config import CriticConfig
from csil_ros.core.normalization import ObservationNormalizer
import torch
from torch import nn


class Critic(nn.Module):
    """
    Q(s, a): Linear -> LayerNorm -> tanh -> Linear -> ELU -> Linear(1) per head.

    With num_critics > 1 the heads run as one batched network and forward returns their
    minimum (twin critics); with one head it is the reference's single critic.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: CriticConfig):
        super().__init__()
        self.normalizer = ObservationNormalizer(obs_dim)
        width, heads = config.hidden_size, config.num_critics
        if width < 1 or heads < 1:
            raise ValueError(f'critic hidden_size and num_critics must be >= 1, got {config}')
        self.heads = nn.ModuleList(
            nn.Sequential(
                nn.Linear(obs_dim + action_dim, width), nn.LayerNorm(width), nn.Tanh(),
                nn.Linear(width, width), nn.ELU(), nn.Linear(width, 1))
            for _ in range(heads))

    def all_heads(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Return every head's Q value, shape (heads, batch)."""
        x = torch.cat((self.normalizer(obs), action), dim=-1)
        return torch.stack([head(x).squeeze(-1) for head in self.heads])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Return Q(s, a), the minimum over heads, shape (batch,)."""
        return self.all_heads(obs, action).min(0).values
