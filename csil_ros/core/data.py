"""
The demonstration data set: CSIL's (s, a, s', a', done) with episode structure.

Stored as safetensors (arrays) with JSON metadata: the same safe, mmap-able format as the policy
weights, readable without this package, and nothing in it can execute code when loaded.
"""

from dataclasses import dataclass, field
import json
from pathlib import Path

from csil_ros.core.formats import check_not_foreign
import numpy as np
from safetensors import safe_open, SafetensorError
from safetensors.numpy import load, load_file, save, save_file

DATASET_FORMAT = 'csil_ros.demonstrations/1'
_ARRAYS = ('observation', 'action', 'next_observation', 'next_action', 'next_action_valid',
           'terminal', 'truncated', 'episode_index')


@dataclass
class DemonstrationSet:
    """
    Transitions in episode order; row i is (s_i, a_i, s'_i, a'_i) of episode episode_index[i].

    terminal marks a true end (no bootstrap), truncated a time limit (bootstrap from s'). The
    SARSA next action a' is the demonstrator's next action within the episode; on the last step
    of an episode there is none, next_action_valid is False and a learner must choose a' itself.
    """

    observation: np.ndarray  # (N, obs_dim) float32
    action: np.ndarray  # (N, action_dim) float32 in [-1, 1]
    next_observation: np.ndarray  # (N, obs_dim) float32
    next_action: np.ndarray  # (N, action_dim) float32, zeros where not valid
    next_action_valid: np.ndarray  # (N,) bool
    terminal: np.ndarray  # (N,) bool
    truncated: np.ndarray  # (N,) bool
    episode_index: np.ndarray  # (N,) int64, 0..episodes-1
    metadata: dict = field(default_factory=dict)  # provenance: source bags, contract, task

    def __post_init__(self):
        """Check shapes and dtypes so that a bad set fails here, not in the learner."""
        n = len(self.observation)
        for name in _ARRAYS:
            if len(getattr(self, name)) != n:
                raise ValueError(f'demonstration array {name!r} has {len(getattr(self, name))} '
                                 f'rows, observation has {n}')
        if n == 0:
            raise ValueError('a demonstration set needs at least one transition')
        for name in ('observation', 'next_observation', 'action', 'next_action'):
            arr = getattr(self, name)
            if arr.ndim != 2 or not np.all(np.isfinite(arr)):
                raise ValueError(f'demonstration array {name!r} must be 2-D and finite')
        if self.observation.shape != self.next_observation.shape:
            raise ValueError('observation and next_observation shapes differ')
        if np.abs(self.action).max() > 1.0 + 1e-6:
            raise ValueError('demonstration actions must be normalised to [-1, 1]')

    @property
    def obs_dim(self) -> int:
        """Return the observation size."""
        return self.observation.shape[1]

    @property
    def action_dim(self) -> int:
        """Return the action size."""
        return self.action.shape[1]

    @property
    def num_episodes(self) -> int:
        """Return the number of episodes."""
        return int(self.episode_index.max()) + 1

    def observation_statistics(self):
        """Return per-dimension mean and std over observations and next observations."""
        both = np.concatenate((self.observation, self.next_observation))
        return both.mean(0), both.std(0)

    def first_episodes(self, count: int) -> 'DemonstrationSet':
        """Return the subset of the first `count` episodes (the paper's protocol)."""
        if count < 1 or count > self.num_episodes:
            raise ValueError(f'asked for {count} episodes, the set has {self.num_episodes}')
        keep = self.episode_index < count
        return DemonstrationSet(
            **{name: getattr(self, name)[keep] for name in _ARRAYS},
            metadata=dict(self.metadata, episodes_used=count))

    def _arrays(self):
        """Return the arrays and the metadata that the .safetensors form holds."""
        arrays = {name: np.ascontiguousarray(getattr(self, name)) for name in _ARRAYS}
        arrays['next_action_valid'] = arrays['next_action_valid'].astype(np.uint8)
        arrays['terminal'] = arrays['terminal'].astype(np.uint8)
        arrays['truncated'] = arrays['truncated'].astype(np.uint8)
        mean, std = self.observation_statistics()
        arrays['observation_mean'] = mean.astype(np.float32)
        arrays['observation_std'] = std.astype(np.float32)
        return arrays, {'format': DATASET_FORMAT, 'metadata': json.dumps(self.metadata)}

    def save(self, path) -> None:
        """Write the set to a .safetensors file."""
        arrays, meta = self._arrays()
        save_file(arrays, str(path), metadata=meta)

    def to_bytes(self) -> bytes:
        """Return the .safetensors bytes that save() writes (the replay node publishes them)."""
        arrays, meta = self._arrays()
        return save(arrays, metadata=meta)

    @classmethod
    def load(cls, path) -> 'DemonstrationSet':
        """Read a set written by save (or by the rosbag importer)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'no demonstration file at {path}')
        with open(path, 'rb') as handle:
            check_not_foreign(handle.read(16), str(path))
        try:
            with safe_open(str(path), framework='numpy') as handle:
                meta = handle.metadata() or {}
            return cls._from_arrays(meta, lambda: load_file(str(path)), str(path))
        except SafetensorError as err:
            raise ValueError(f'{path} is not valid safetensors data: {err}') from None

    @classmethod
    def from_bytes(cls, data: bytes, source: str = 'the message') -> 'DemonstrationSet':
        """Parse the bytes of to_bytes (or of a saved file); raise ValueError if they are not."""
        check_not_foreign(data, source)
        try:
            size = int.from_bytes(data[:8], 'little')
            header = json.loads(bytes(data[8:8 + size])) if 0 < size <= len(data) - 8 else None
        except ValueError:
            header = None
        if not isinstance(header, dict):
            raise ValueError(f'{source} is not safetensors data')
        meta = header.get('__metadata__')
        meta = meta if isinstance(meta, dict) else {}
        try:
            return cls._from_arrays(meta, lambda: load(bytes(data)), source)
        except SafetensorError as err:
            raise ValueError(f'{source} is not valid safetensors data: {err}') from None

    @classmethod
    def _from_arrays(cls, meta, read, source) -> 'DemonstrationSet':
        """Build a set from safetensors metadata and read() -> arrays, checking the format."""
        if meta.get('format') != DATASET_FORMAT:
            raise ValueError(f'{source} is not a csil_ros demonstration set (format '
                             f'{meta.get("format")!r}, expected {DATASET_FORMAT!r})')
        arrays = read()
        missing = [name for name in _ARRAYS if name not in arrays]
        if missing:
            raise ValueError(f'{source} lacks the arrays {missing}')
        values = {name: arrays[name] for name in _ARRAYS}
        for name in ('next_action_valid', 'terminal', 'truncated'):
            values[name] = values[name].astype(bool)
        return cls(**values, metadata=json.loads(meta.get('metadata', '{}')))


def transitions_from_episodes(episodes, metadata=None) -> DemonstrationSet:
    """
    Build a set from episodes, each a dict with 'observations' (T+1, o), 'actions' (T, a).

    Each episode dict also carries 'terminal' (bool: the last step ended the task) and optionally
    'truncated' (bool, default: not terminal).
    """
    parts = {name: [] for name in _ARRAYS}
    for index, episode in enumerate(episodes):
        obs = np.asarray(episode['observations'], dtype=np.float32)
        act = np.asarray(episode['actions'], dtype=np.float32)
        steps = len(act)
        if steps < 1 or len(obs) != steps + 1:
            raise ValueError(f'episode {index}: need T >= 1 actions and T + 1 observations, got '
                             f'{steps} and {len(obs)}')
        terminal = bool(episode['terminal'])
        truncated = bool(episode.get('truncated', not terminal))
        next_action = np.zeros_like(act)
        next_action[:-1] = act[1:]
        valid = np.ones(steps, dtype=bool)
        valid[-1] = False
        end = np.zeros(steps, dtype=bool)
        parts['observation'].append(obs[:-1])
        parts['action'].append(act)
        parts['next_observation'].append(obs[1:])
        parts['next_action'].append(next_action)
        parts['next_action_valid'].append(valid)
        parts['terminal'].append(np.concatenate((end[:-1], [terminal])))
        parts['truncated'].append(np.concatenate((end[:-1], [truncated])))
        parts['episode_index'].append(np.full(steps, index, dtype=np.int64))
    if not parts['observation']:
        raise ValueError('no episodes given')
    return DemonstrationSet(**{k: np.concatenate(v) for k, v in parts.items()},
                            metadata=metadata or {})
