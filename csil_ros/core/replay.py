"""
Replay: a fixed demonstration store and an online FIFO ring buffer, sampled in a mix.

Demonstrations are never inserted into the online buffer (csil-implementation.md, Phase 3); each
update draws demo_batch_size demonstration and online_batch_size online transitions.
"""

from dataclasses import dataclass

from csil_ros.core.data import DemonstrationSet
import numpy as np
import torch


@dataclass
class Batch:
    """A minibatch of transitions as tensors on the learner's device."""

    observation: torch.Tensor  # (B, obs_dim)
    action: torch.Tensor  # (B, action_dim)
    next_observation: torch.Tensor  # (B, obs_dim)
    discount: torch.Tensor  # (B,) 0 at true terminal states, 1 otherwise (truncation bootstraps)
    reward: torch.Tensor = None  # (B,) environment reward where known (SAC experts only)
    next_action: torch.Tensor = None  # (B, action_dim) demonstrator's a' (demonstrations only)
    next_action_valid: torch.Tensor = None  # (B,) bool, False at the last step of an episode

    def __len__(self):
        """Return the batch size."""
        return self.observation.shape[0]


def _sample_indices(size: int, count: int, generator: torch.Generator) -> torch.Tensor:
    return torch.randint(0, size, (count,), generator=generator)


class DemonstrationReplay:
    """All demonstration transitions as tensors, sampled uniformly with replacement."""

    def __init__(self, demos: DemonstrationSet, device='cpu'):
        def tensor(x, dtype=torch.float32):
            return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)
        self.observation = tensor(demos.observation)
        self.action = tensor(demos.action)
        self.next_observation = tensor(demos.next_observation)
        self.next_action = tensor(demos.next_action)
        self.next_action_valid = tensor(demos.next_action_valid, torch.bool)
        self.discount = 1.0 - tensor(demos.terminal)
        self.device = device

    def __len__(self):
        """Return the number of demonstration transitions."""
        return self.observation.shape[0]

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """Draw batch_size transitions with replacement."""
        idx = _sample_indices(len(self), batch_size, generator).to(self.device)
        return Batch(
            observation=self.observation[idx], action=self.action[idx],
            next_observation=self.next_observation[idx], discount=self.discount[idx],
            next_action=self.next_action[idx], next_action_valid=self.next_action_valid[idx])


class OnlineReplay:
    """FIFO ring buffer of online transitions; storage grows by doubling up to capacity."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int, device='cpu'):
        if capacity < 1:
            raise ValueError(f'replay capacity must be >= 1, got {capacity}')
        self.obs_dim, self.action_dim, self.capacity, self.device = (
            obs_dim, action_dim, capacity, device)
        self._allocated = 0
        self._store = {}
        self._next = 0  # slot the next insert goes to
        self.size = 0
        self.inserted = 0  # total ever inserted (for rate limiting and logging)
        self._grow(min(capacity, 4096))

    def _grow(self, rows: int):
        widths = {'observation': self.obs_dim, 'action': self.action_dim,
                  'next_observation': self.obs_dim, 'reward': 0, 'discount': 0}
        new = {}
        for name, width in widths.items():
            shape = (rows, width) if width else (rows,)
            new[name] = torch.zeros(shape, dtype=torch.float32, device=self.device)
            if self._allocated:
                new[name][:self._allocated] = self._store[name]
        self._store, self._allocated = new, rows

    def __len__(self):
        """Return the number of transitions held."""
        return self.size

    def add(self, observation, action, reward, next_observation, terminal):
        """Insert one transition or a batch of them (leading batch axis)."""
        obs = torch.as_tensor(np.asarray(observation, dtype=np.float32), device=self.device)
        single = obs.ndim == 1
        columns = {
            'observation': obs,
            'action': torch.as_tensor(np.asarray(action, dtype=np.float32)),
            'next_observation': torch.as_tensor(np.asarray(next_observation, dtype=np.float32)),
            'reward': torch.as_tensor(np.asarray(reward, dtype=np.float32)),
            'discount': 1.0 - torch.as_tensor(np.asarray(terminal, dtype=np.float32)),
        }
        if single:
            columns = {k: v.reshape(1, *v.shape) for k, v in columns.items()}
        count = columns['observation'].shape[0]
        if columns['observation'].shape[1] != self.obs_dim or \
                columns['action'].shape[1] != self.action_dim:
            raise ValueError(
                f'transition sizes {tuple(columns["observation"].shape[1:])}, '
                f'{tuple(columns["action"].shape[1:])} do not match the buffer '
                f'({self.obs_dim}, {self.action_dim})')
        for start in range(0, count, self.capacity):
            self._add_chunk({k: v[start:start + self.capacity] for k, v in columns.items()})

    def _add_chunk(self, columns):
        count = columns['observation'].shape[0]
        while self._allocated < self.capacity and self._next + count > self._allocated:
            self._grow(min(self.capacity, 2 * self._allocated))
        slots = (torch.arange(count) + self._next) % self.capacity
        for name, value in columns.items():
            self._store[name][slots] = value.to(self.device)
        self._next = (self._next + count) % self.capacity
        self.size = min(self.capacity, self.size + count)
        self.inserted += count

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """Draw batch_size transitions uniformly with replacement."""
        if self.size == 0:
            raise RuntimeError('cannot sample from an empty online replay')
        idx = _sample_indices(self.size, batch_size, generator).to(self.device)
        s = self._store
        return Batch(observation=s['observation'][idx], action=s['action'][idx],
                     next_observation=s['next_observation'][idx], discount=s['discount'][idx],
                     reward=s['reward'][idx])

    def state_dict(self) -> dict:
        """Return the held transitions in insertion order (for learner checkpoints)."""
        order = (torch.arange(self.size) + (self._next - self.size)) % self.capacity
        return {'columns': {k: v[order].cpu() for k, v in self._store.items()},
                'inserted': self.inserted}

    def load_state_dict(self, state: dict) -> None:
        """Replace the contents with a state written by state_dict."""
        self.size, self._next, self.inserted = 0, 0, 0
        columns = state['columns']
        if len(columns['observation']):
            self._add_chunk({k: v.to(self.device) for k, v in columns.items()})
        self.inserted = int(state['inserted'])
