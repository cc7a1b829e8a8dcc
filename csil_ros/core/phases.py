"""A pretraining phase in progress (BC or critic pretraining), resumable between its steps."""

from dataclasses import dataclass, field
from typing import Optional

import torch


@dataclass
class PhaseInProgress:
    """
    One started pretraining phase: its step budget, the steps taken and its own optimiser.

    A run stopped inside a phase checkpoints this (state_dict) and continues at step `done`
    with the optimiser's moments and torch's global generator as they were, so the resumed
    phase ends with the weights of an uninterrupted one (on the same device and threads).
    """

    name: str  # 'bc' or 'critic_pretrain': which Learner call runs it
    steps: int  # the phase's step budget
    optimizer: torch.optim.Optimizer  # the phase's Adam (Phase 1 on the actor, Phase 2 the critic)
    done: int = 0  # optimiser steps taken so far
    # torch's global generator at the last checkpoint (the flow-matching BC loss draws from it);
    # None: not restored, leave it as it is.
    torch_rng: Optional[torch.Tensor] = field(default=None, repr=False)

    def __post_init__(self):
        """Refuse a budget or a step count that cannot be a phase's."""
        if self.name not in ('bc', 'critic_pretrain'):
            raise ValueError(f'phase must be bc or critic_pretrain, got {self.name!r}')
        if self.steps < 0 or not 0 <= self.done <= self.steps:
            raise ValueError(f'phase {self.name}: {self.done} steps done of {self.steps}')

    def state_dict(self) -> dict:
        """Return the phase's name, budget, progress, optimiser and global generator state."""
        return {'name': self.name, 'steps': self.steps, 'done': self.done,
                'optimizer': self.optimizer.state_dict(), 'torch_rng': torch.get_rng_state()}

    @classmethod
    def from_state_dict(cls, state: dict, optimizer: torch.optim.Optimizer):
        """Rebuild a phase from state_dict around a fresh optimiser of the same parameters."""
        optimizer.load_state_dict(state['optimizer'])
        return cls(state['name'], int(state['steps']), optimizer, int(state['done']),
                   state['torch_rng'])

    def restore_torch_rng(self) -> None:
        """Put torch's global generator back where the checkpoint found it (once)."""
        if self.torch_rng is not None:
            torch.set_rng_state(self.torch_rng)
            self.torch_rng = None
