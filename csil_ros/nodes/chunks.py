"""
The policy node's action chunks: H actions per policy call, executed open loop (no ROS here).

A policy whose weights say chunk H (PolicyConfig.chunk; its action is H * d values,
csil_ros/core/chunks.py) is called only at a chunk start; the node then sends the chunk's
actions one per observation it answers, without calling the policy. The running chunk is
dropped (flushed, counted by reason):

* at an episode's first observation (as the episode tracker places it) and at its end event:
  a chunk never spans episodes. Not at the start event: DDS does not order it with the first
  observation, which may already have started the episode's first chunk;
* whenever the safe behaviour goes out (a bad or stale observation, a non-finite action): the
  robot did not follow the chunk, so its later actions no longer fit the state.

Received weights become active only at a chunk boundary (the node's swap point waits for the
chunk's end), so every chunk comes from one weights version. A chunk with a non-finite value is
refused whole: the node answers with the safe behaviour. Every executed step is still its own
transition row; the learner assembles chunk transitions from them.
"""

from collections import Counter

from csil_ros.core.chunks import ActionQueue
import numpy as np
import torch


class ChunkExecutor:
    """The running chunk of one policy node (module docstring)."""

    def __init__(self, action_dim: int):
        """Execute chunks of `action_dim`-valued robot actions (the contract's d)."""
        self.queue = ActionQueue(action_dim)
        self.counts = Counter()  # policy_calls, flushes, flushed_actions, flushed_<reason>

    @property
    def boundary(self) -> bool:
        """Return whether no chunk is running (a safe point for a weights swap)."""
        return self.queue.boundary

    def next_action(self, policy, observation: np.ndarray, deterministic: bool,
                    generator: torch.Generator):
        """
        Return (action, called): the running chunk's next action, or a new chunk's first.

        called says whether the policy was called for it. The policy's mode is used for
        deterministic (evaluation) episodes, a sample otherwise; a non-finite chunk comes back
        whole (H * d values), for the guard to refuse.
        """
        action = self.queue.pop()
        if action is not None:
            return action, False
        with torch.no_grad():
            distribution = policy(torch.from_numpy(observation)[None])
            flat = (distribution.mode() if deterministic
                    else distribution.rsample(generator))[0].numpy()
        self.counts['policy_calls'] += 1
        if not np.all(np.isfinite(flat)):
            return flat, True
        return self.queue.start(flat), True

    def flush(self, reason: str) -> int:
        """Drop the rest of the running chunk (module docstring); return the actions dropped."""
        dropped = self.queue.clear()
        if dropped:
            self.counts['flushes'] += 1
            self.counts[f'flushed_{reason}'] += 1
            self.counts['flushed_actions'] += dropped
        return dropped

    def diagnostics(self) -> dict:
        """Return the counts for /diagnostics."""
        return {'chunk_policy_calls': self.counts['policy_calls'],
                'chunk_flushes': self.counts['flushes'],
                'chunk_flushed_actions': self.counts['flushed_actions']}
