"""
Action chunks (seed Section 3, "Action sequence prediction"): H actions executed open loop.

A chunk policy maps s_t to the extended action A_t = [a_t, ..., a_{t+H-1}] (H * d values in
[-1, 1]) that the robot executes step by step without looking. Policy evaluation works on the
extended action: Q(s_t, A_t) bootstraps from s_{t+H} with the discount gamma**H. (The seed
writes [a_t, ..., a_{t+H}] and V(s_{t+H+1}), H + 1 actions; here a chunk of H actions ends at
s_{t+H}.) CSIL's coherent reward alpha (log pi(A|s) - log p(A)), its alpha = 1 / (H d) and the
uniform prior on [-1, 1]^(H d) follow from the policy's action size alone (core/spaces.py).

The replay keeps per-step transitions (the wire format does not change); ChunkAssembler turns
consecutive steps of one episode into chunk transitions on the learner's side, for the
demonstrations and for the online stream alike. Every window of H consecutive executed steps is
a chunk transition, not only the windows executed as one chunk: the learner is off-policy, and
H actions executed open loop are a valid sample of the extended action whatever chose them. At
an episode's end:

* terminal: the windows that reach the terminal state are padded by repeating the last action
  (after termination the actions change nothing) and are terminal (no bootstrap);
* time limit (truncated), or an end never seen (a step missing, the next episode started): the
  windows that run past the end are dropped: their extended action was not executed in full and
  s_{t+H} does not exist, so no target bootstraps correctly from them.

With H = 1 every step is its own chunk: the transitions are the per-step ones, value for value.
"""

from collections import Counter, deque
from dataclasses import dataclass

from csil_ros.core.data import DemonstrationSet
import numpy as np


def check_chunk(chunk: int) -> int:
    """Validate a chunk length H (actions per policy call): an integer >= 1."""
    if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
        raise ValueError(f'the action chunk must be an integer >= 1, got {chunk!r}')
    return int(chunk)


def chunk_discount(gamma: float, chunk: int) -> float:
    """Return the discount of one chunk transition, gamma**H: the critic bootstraps H steps on."""
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f'the discount must be in [0, 1), got {gamma}')
    return float(gamma) ** check_chunk(chunk)


def chunk_action_dim(action_dim: int, chunk: int) -> int:
    """Return the policy's action size H * d for d-dimensional robot actions."""
    if action_dim < 1:
        raise ValueError(f'action_dim must be >= 1, got {action_dim}')
    return action_dim * check_chunk(chunk)


def step_action_dim(policy_action_dim: int, chunk: int) -> int:
    """Return the robot's action size d of a policy with H * d outputs, or raise ValueError."""
    chunk = check_chunk(chunk)
    if policy_action_dim < 1 or policy_action_dim % chunk:
        raise ValueError(f'a policy with {policy_action_dim} action outputs cannot emit chunks '
                         f'of {chunk} actions (not a multiple)')
    return policy_action_dim // chunk


@dataclass
class ChunkTransitions:
    """Chunk transitions (s_t, A_t, r, s_{t+H}) as arrays, in the order they were completed."""

    observation: np.ndarray  # (N, obs_dim) float32: s_t
    action: np.ndarray  # (N, H * d) float32: a_t .. a_{t+H-1}, padded at a terminal end
    reward: np.ndarray  # (N,) float32: sum over the executed steps i of gamma**i r_{t+i}
    next_observation: np.ndarray  # (N, obs_dim) float32: s_{t+H}, or the terminal state
    terminal: np.ndarray  # (N,) bool: the window reaches a terminal state (no bootstrap)
    truncated: np.ndarray  # (N,) bool: the window ends exactly at a time limit (bootstraps)
    episode: np.ndarray  # (N,) int64: the episode of the steps
    start: np.ndarray  # (N,) int64: step index of s_t within its episode

    def __len__(self):
        """Return the number of chunk transitions."""
        return len(self.observation)


class ChunkAssembler:
    """
    Streams of per-step transitions in, chunk transitions out (module docstring).

    Steps arrive per stream (a robot) in order; a stream's steps form one window while they
    belong to one episode with consecutive step indices. `counts` has `chunks`, `padded`
    (terminal windows padded with the last action) and `dropped` (windows cut by a time limit,
    a missing step or an end never seen).
    """

    def __init__(self, chunk: int, obs_dim: int, action_dim: int, gamma: float = 1.0):
        """Assemble windows of `chunk` steps; gamma discounts the rewards within a window."""
        self.chunk, self.obs_dim, self.action_dim = check_chunk(chunk), obs_dim, action_dim
        self.powers = np.asarray(gamma, dtype=np.float64) ** np.arange(self.chunk)
        self._open = {}  # stream -> [episode, last step, deque of (obs, action, reward, next)]
        self.counts = Counter()

    def add(self, stream, episode, step, observation, action, reward, next_observation,
            terminal, truncated) -> ChunkTransitions:
        """Take N per-step transitions (arrays with a leading axis); return what they complete."""
        out = []
        columns = (np.asarray(stream), np.asarray(episode), np.asarray(step),
                   np.asarray(observation, dtype=np.float32),
                   np.asarray(action, dtype=np.float32), np.asarray(reward, dtype=np.float32),
                   np.asarray(next_observation, dtype=np.float32),
                   np.asarray(terminal, dtype=bool), np.asarray(truncated, dtype=bool))
        if columns[4].ndim != 2 or columns[4].shape[1] != self.action_dim or \
                columns[3].shape[1:] != (self.obs_dim,):
            raise ValueError(f'steps of sizes {columns[3].shape[1:]}, {columns[4].shape[1:]}; '
                             f'the assembler takes ({self.obs_dim},), ({self.action_dim},)')
        for key, ep, index, obs, act, rew, nxt, term, trunc in zip(*columns):
            self._step(out, int(key), int(ep), int(index), (obs, act, rew, nxt),
                       bool(term), bool(trunc))
        return self._stack(out)

    def _step(self, out, key, episode, index, values, terminal, truncated):
        current = self._open.get(key)
        if current is None or current[0] != episode or index != current[1] + 1:
            if current is not None:  # its last H - 1 windows never completed
                self.counts['dropped'] += min(len(current[2]), self.chunk - 1)
            current = self._open[key] = [episode, index, deque(maxlen=self.chunk)]
        current[1] = index
        steps = current[2]
        steps.append(values)
        if len(steps) == self.chunk:
            out.append(self._window(list(steps), episode, index - self.chunk + 1,
                                    terminal, truncated))
        if not (terminal or truncated):
            return
        del self._open[key]
        tail = list(steps)[1:] if len(steps) == self.chunk else list(steps)
        for offset in range(len(tail)):
            if terminal:
                out.append(self._window(tail[offset:], episode,
                                        index - len(tail) + offset + 1, True, False))
                self.counts['padded'] += 1
            else:
                self.counts['dropped'] += 1

    def _window(self, steps, episode, start, terminal, truncated):
        """Return one chunk transition from its executed steps (padded when fewer than H)."""
        actions = [s[1] for s in steps] + [steps[-1][1]] * (self.chunk - len(steps))
        rewards = np.asarray([s[2] for s in steps], dtype=np.float64)
        self.counts['chunks'] += 1
        return (steps[0][0], np.concatenate(actions),
                float(np.dot(self.powers[:len(steps)], rewards)), steps[-1][3], terminal,
                truncated and len(steps) == self.chunk, episode, start)

    def _stack(self, out) -> ChunkTransitions:
        if not out:
            return ChunkTransitions(
                np.zeros((0, self.obs_dim), np.float32),
                np.zeros((0, self.chunk * self.action_dim), np.float32),
                np.zeros(0, np.float32), np.zeros((0, self.obs_dim), np.float32),
                np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, np.int64),
                np.zeros(0, np.int64))
        obs, act, rew, nxt, term, trunc, ep, start = zip(*out)
        return ChunkTransitions(
            np.stack(obs), np.stack(act), np.asarray(rew, dtype=np.float32), np.stack(nxt),
            np.asarray(term, dtype=bool), np.asarray(trunc, dtype=bool),
            np.asarray(ep, dtype=np.int64), np.asarray(start, dtype=np.int64))


def chunk_demonstrations(demos: DemonstrationSet, chunk: int) -> DemonstrationSet:
    """
    Return the chunk transitions of a demonstration set: every window, stride 1 (more BC data).

    Each episode goes through one ChunkAssembler as a stream. The SARSA next action of the
    window at step t is the demonstrator's next chunk, the window at t + H of the same episode;
    where there is none (the chunk ends the episode) next_action_valid is False, as at the last
    step of a per-step set.
    """
    chunk = check_chunk(chunk)
    assembler = ChunkAssembler(chunk, demos.obs_dim, demos.action_dim)
    steps = np.zeros(len(demos.observation), dtype=np.int64)
    for episode in np.unique(demos.episode_index):
        rows = np.nonzero(demos.episode_index == episode)[0]
        steps[rows] = np.arange(len(rows))
    last = np.ones(len(steps), dtype=bool)
    last[:-1] = demos.episode_index[1:] != demos.episode_index[:-1]
    windows = assembler.add(
        np.zeros(len(steps)), demos.episode_index, steps, demos.observation, demos.action,
        np.zeros(len(steps)), demos.next_observation, demos.terminal & last,
        demos.truncated & last)
    if not len(windows):
        raise ValueError(f'no demonstration episode is long enough for chunks of {chunk} '
                         f'actions')
    where = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(windows.episode, windows.start))}
    following = np.asarray([where.get((int(e), int(s) + chunk), -1)
                            for e, s in zip(windows.episode, windows.start)])
    valid = following >= 0
    next_action = np.where(valid[:, None], windows.action[following], 0.0).astype(np.float32)
    return DemonstrationSet(
        observation=windows.observation, action=windows.action,
        next_observation=windows.next_observation, next_action=next_action,
        next_action_valid=valid, terminal=windows.terminal, truncated=windows.truncated,
        episode_index=windows.episode, metadata=dict(demos.metadata, chunk=chunk))


class ActionQueue:
    """The actions of the running chunk, one per control step, executed open loop."""

    def __init__(self, action_dim: int):
        """Queue actions of `action_dim` values (the robot's d)."""
        self.action_dim = action_dim
        self._pending = deque()

    @property
    def boundary(self) -> bool:
        """Return whether no chunk is running: the next action needs a policy call."""
        return not self._pending

    def start(self, flat) -> np.ndarray:
        """Queue a new chunk (H * d values, step-major) and return its first action."""
        flat = np.asarray(flat, dtype=np.float32).reshape(-1)
        if flat.size == 0 or flat.size % self.action_dim:
            raise ValueError(f'a chunk of {flat.size} values is not a whole number of '
                             f'{self.action_dim}-d actions')
        actions = flat.reshape(-1, self.action_dim)
        self._pending = deque(actions[1:])
        return actions[0]

    def pop(self):
        """Return the running chunk's next action, or None at a chunk boundary."""
        return self._pending.popleft() if self._pending else None

    def clear(self) -> int:
        """Drop the rest of the running chunk; return how many actions were dropped."""
        dropped = len(self._pending)
        self._pending.clear()
        return dropped
