"""
The learner's side of the replay stream (no ROS here): sequence bookkeeping and episode scores.

StreamTracker keeps the rows of the stream in replay_seq order without loss or duplicates: it
drops what it holds, stops at a gap (the node then asks for the rows after the last it holds,
README Protocol) and counts new online transitions in the rate limiter. A resumed learner
refills its replay from replay_seq 0 but counted the transitions up to its checkpoint's
replay_seq already, so only later ones count again.

Evaluation rows (flag EVALUATION) pass to the worker, which scores their episodes but keeps
them out of the online replay: the spec stores them at the replay node and never uses them
for updates, so they are not counted either. The online rows reach the replay as chunk
transitions (chunk_rows: per robot and episode, csil_ros/core/chunks.py); with chunks of 1
those are the rows' own transitions.
"""

from collections import OrderedDict
import threading

from csil_ros.core.chunks import ChunkAssembler, ChunkTransitions
from csil_ros.nodes.messages import (EVALUATION, split_rows, STREAM_HEADER, TERMINAL,
                                     TRUNCATED)
import numpy as np

SEQ, ROBOT, EPISODE, STEP, FLAGS = (
    STREAM_HEADER.index(name) for name in ('replay_seq', 'robot', 'episode', 'step', 'flags'))


def flag_set(rows: np.ndarray, flag: int) -> np.ndarray:
    """Return the (N,) bool mask of rows whose flags column has `flag`."""
    return (rows[:, FLAGS].astype(np.int64) & flag) != 0


def chunk_rows(assembler: ChunkAssembler, rows: np.ndarray) -> ChunkTransitions:
    """Feed stream rows (replay_seq order) to the assembler; return the chunks they complete."""
    _, obs, action, next_obs = split_rows(rows, assembler.obs_dim, assembler.action_dim,
                                          STREAM_HEADER)
    # Rows carry no environment reward (the spec); the coherent methods do not need one.
    return assembler.add(rows[:, ROBOT], rows[:, EPISODE], rows[:, STEP], obs, action,
                         np.zeros(len(rows)), next_obs, flag_set(rows, TERMINAL),
                         flag_set(rows, TRUNCATED))


class StreamTracker:
    """Contiguous replay_seq bookkeeping of one learner; thread-safe."""

    def __init__(self, limiter, sink, counted_through: int = 0):
        """Feed kept rows to sink(rows) and count online ones in limiter beyond counted_through."""
        self.limiter, self.sink = limiter, sink
        self.counted_through = int(counted_through)  # resumed: counted before this process
        self.last_held = 0  # highest replay_seq held, all before it held too
        self.rows = self.duplicates = self.gaps = self.evaluation = 0
        self.replay_last_seq = None  # the replay node's last_replay_seq, from its status
        self._lock = threading.Lock()

    def accept(self, rows: np.ndarray):
        """Take a stream batch; return the replay_seq to request after on a gap, else None."""
        with self._lock:
            seq = rows[:, SEQ].astype(np.int64)
            unique, first = np.unique(seq, return_index=True)  # sorted, one row per seq
            self.duplicates += len(seq) - int(np.sum(unique > self.last_held))
            fresh = unique > self.last_held
            unique, rows = unique[fresh], rows[first[fresh]]
            if not len(unique):
                return None
            contiguous = unique == self.last_held + 1 + np.arange(len(unique))
            run = len(unique) if contiguous.all() else int(np.argmin(contiguous))
            gap = run < len(unique)
            if gap:
                self.gaps += 1
            if run:
                taken = rows[:run].copy()
                self.last_held = int(unique[run - 1])
                evaluation = flag_set(taken, EVALUATION)
                counted = ~evaluation & (unique[:run] > self.counted_through)
                self.rows += run
                self.evaluation += int(evaluation.sum())
                self.sink(taken)
                self.limiter.insert(int(counted.sum()))
            return self.last_held if gap else None

    def note_replay_status(self, last_replay_seq: int) -> None:
        """Record how far the replay node's store goes (its status)."""
        self.replay_last_seq = int(last_replay_seq)

    def refilled(self) -> bool:
        """Return whether the replay is held up to the checkpoint's replay_seq (or all stored)."""
        return (self.last_held >= self.counted_through
                or (self.replay_last_seq is not None
                    and self.last_held >= self.replay_last_seq))

    def snapshot(self) -> dict:
        """Return the consistent counts a checkpoint needs: replay_seq, inserts, updates."""
        with self._lock:
            return {'replay_seq': max(self.counted_through, self.last_held),
                    **self.limiter.state()}


class EpisodeScores:
    """
    Sums of the coherent reward per finished episode, paired with the returns the robots report.

    Rows of unfinished episodes are kept per robot (a new episode number replaces an
    unfinished one, whose end was never seen); at most `keep` finished scores and reports wait
    for their partner.
    """

    def __init__(self, obs_dim: int, action_dim: int, keep: int = 200, window: int = 20):
        """Pair up to `keep` episodes; the correlation uses the last `window` pairs."""
        self.obs_slice = slice(len(STREAM_HEADER), len(STREAM_HEADER) + obs_dim)
        self.action_slice = slice(self.obs_slice.stop, self.obs_slice.stop + action_dim)
        self.keep, self.window = keep, window
        self._open = {}  # robot -> (episode, [row blocks])
        self._scores, self._returns = OrderedDict(), OrderedDict()  # (robot, episode) -> value
        self.pairs = []  # (coherent reward sum, return) of matched episodes, oldest first

    def add_rows(self, rows: np.ndarray):
        """Take stream rows; return [(key, observations, actions)] of the episodes they end."""
        finished = []
        ends = flag_set(rows, TERMINAL | TRUNCATED)
        for index in range(len(rows)):
            robot, episode = int(rows[index, ROBOT]), int(rows[index, EPISODE])
            current = self._open.get(robot)
            if current is None or current[0] != episode:
                current = self._open[robot] = (episode, [])
            current[1].append(rows[index])
            if ends[index]:
                block = np.stack(self._open.pop(robot)[1])
                finished.append(((robot, episode), block[:, self.obs_slice],
                                 block[:, self.action_slice]))
        return finished

    def _store(self, table, key, value):
        table[key] = value
        while len(table) > self.keep:
            table.popitem(last=False)
        if key in self._scores and key in self._returns:
            self.pairs.append((self._scores.pop(key), self._returns.pop(key)))
            del self.pairs[:-self.window]

    def add_score(self, key, coherent_sum: float) -> None:
        """Record the coherent reward sum of a finished episode."""
        self._store(self._scores, key, float(coherent_sum))

    def add_report(self, report: dict) -> None:
        """Record a policy/episodes report ({'robot', 'episode', 'return', ...})."""
        self._store(self._returns, (int(report['robot']), int(report['episode'])),
                    float(report['return']))

    def correlation(self):
        """Return Pearson's r over the last window of pairs, or None with < 3 or constant."""
        if len(self.pairs) < 3:
            return None
        values = np.asarray(self.pairs)
        if np.ptp(values[:, 0]) == 0.0 or np.ptp(values[:, 1]) == 0.0:
            return None
        return float(np.corrcoef(values[:, 0], values[:, 1])[0, 1])
