"""
Per-robot sequence bookkeeping: which transitions are duplicates, which were never received.

Each policy node numbers its transitions 0, 1, 2, ... in the row's ``seq`` column. A seq above
the robot's last stored seq + 1 leaves a gap: the seqs skipped are *missing*, lost on the way
or still to come, because a policy node sends again what the replay node has not acknowledged
(csil_ros/nodes/outbox.py), so a resent row can come after newer ones. A row whose seq is
missing fills its gap and is stored; a row whose seq is stored already is a duplicate.

A seq 0 again is a restarted policy node counting from 0: a new *session* begins, its rows are
stored and the restart is counted; the missing seqs of the session before can no longer come
and stay counted in ``gaps``. A seq 0 starts a new session when the current one holds a seq 0
with other values and a higher seq: the same row again is a resend, a duplicate. Not told
apart: a restart after a session of the single transition seq 0, or whose seq 0 row is bit for
bit the stored one (a simulation restarted with the same seeds and weights), is taken for a
resend; one whose seq 0 comes while the session before still misses its own seq 0 is taken for
that row. (An experiment run starts with an empty store, so neither arises there.)

The state is rebuilt from the stored rows in store order (the store's recovery), which takes
the same decisions as were taken when the rows arrived.
"""

from bisect import bisect_right
from dataclasses import dataclass, field, replace

import numpy as np

ROBOT_COLUMN = 0  # column of the robot id in a transition row
SEQ_COLUMN = 1  # column of the policy node's transition counter
_EXACT = 2.0 ** 53  # float64 holds every integer below this exactly
NEW, FILL, RESTART, DUPLICATE = 'new', 'fill', 'restart', 'duplicate'  # what a row is


def valid_ids(rows: np.ndarray) -> np.ndarray:
    """Return a mask of the rows whose robot and seq are non-negative integers below 2**53."""
    ids = rows[:, [ROBOT_COLUMN, SEQ_COLUMN]]
    return np.all((ids >= 0) & (ids < _EXACT) & (ids == np.floor(ids)), axis=1)


@dataclass
class RobotState:
    """One robot's stored seqs: its current session (module docstring) and totals."""

    last: int = -1  # highest seq stored in the current session (-1: none yet)
    missing: list = field(default_factory=list)  # (first, last), ascending: seqs not stored
    missing_count: int = 0  # seqs in `missing`
    zero: np.ndarray = None  # the current session's seq 0 row, None while it is missing
    count: int = 0  # stored rows, all sessions
    lost: int = 0  # seqs that earlier sessions never got (they cannot come any more)
    restarts: int = 0  # times a new session began
    filled: int = 0  # rows stored into a gap (after a higher seq of their session)

    def copy(self) -> 'RobotState':
        """Return a copy whose changes leave this one as it is."""
        return replace(self, missing=list(self.missing))

    def _range(self, seq: int) -> int:
        """Return the index in `missing` of the range holding `seq`, or -1."""
        index = bisect_right(self.missing, seq, key=lambda pair: pair[0]) - 1
        return index if index >= 0 and self.missing[index][1] >= seq else -1

    def kind(self, seq: int, row: np.ndarray) -> str:
        """Return what a row with `seq` is to this robot: NEW, FILL, RESTART or DUPLICATE."""
        if seq > self.last:
            return NEW
        if self._range(seq) >= 0:
            return FILL
        if seq == 0 and self.last > 0 and not np.array_equal(row, self.zero):
            return RESTART
        return DUPLICATE

    def take(self, seq: int, row: np.ndarray, kind: str) -> None:
        """Account for a stored row of `kind` (a DUPLICATE only counts: stored by other code)."""
        self.count += 1
        if kind == NEW:
            if seq > self.last + 1:
                self.missing.append((self.last + 1, seq - 1))
                self.missing_count += seq - 1 - self.last
            self.last = seq
        elif kind == FILL:
            index = self._range(seq)
            first, end = self.missing[index]
            self.missing[index:index + 1] = [(a, b) for a, b in ((first, seq - 1),
                                                                 (seq + 1, end)) if a <= b]
            self.missing_count -= 1
            self.filled += 1
        elif kind == RESTART:
            self.lost += self.missing_count
            self.missing, self.missing_count, self.last = [], 0, 0
            self.restarts += 1
        if seq == 0 and kind != DUPLICATE:
            self.zero = np.array(row, dtype=np.float64)

    def extend(self, seqs: np.ndarray, rows: np.ndarray) -> bool:
        """Take strictly increasing seqs above `last` at once; return False for any other."""
        if seqs[0] <= self.last or np.any(np.diff(seqs) <= 0):
            return False
        previous = np.concatenate(([self.last], seqs[:-1]))
        skipped = seqs - previous > 1
        self.missing.extend(zip((previous[skipped] + 1).tolist(), (seqs[skipped] - 1).tolist()))
        self.missing_count += int(np.sum(seqs[skipped] - previous[skipped] - 1))
        self.count += len(seqs)
        self.last = int(seqs[-1])
        if seqs[0] == 0:
            self.zero = np.array(rows[0], dtype=np.float64)
        return True

    def shown_missing(self, limit: int) -> list:
        """Return up to `limit` [first, last] ranges that cover every missing seq."""
        shown = [list(pair) for pair in self.missing[:limit]]
        if len(self.missing) > limit:
            shown[-1][1] = self.missing[-1][1]  # covers stored seqs too: they come again
        return shown


class RobotSequences:
    """Per-robot RobotState, rebuilt from the stored rows (module docstring)."""

    def __init__(self):
        """Start with no robot seen."""
        self.robots = {}  # robot id -> RobotState

    def _table(self, name: str) -> dict:
        return {robot: getattr(state, name) for robot, state in self.robots.items()}

    @property
    def last(self) -> dict:
        """Return robot -> highest seq stored in its current session."""
        return self._table('last')

    @property
    def count(self) -> dict:
        """Return robot -> stored rows."""
        return self._table('count')

    @property
    def gaps(self) -> dict:
        """Return robot -> seqs never received: missing now, and lost by earlier sessions."""
        return {robot: state.lost + state.missing_count for robot, state in self.robots.items()}

    @property
    def restarts(self) -> dict:
        """Return robot -> times its policy node restarted (seq back to 0)."""
        return self._table('restarts')

    @property
    def filled(self) -> dict:
        """Return robot -> rows stored into a gap."""
        return self._table('filled')

    def missing(self, limit: int) -> dict:
        """Return robot -> its missing seq ranges (RobotState.shown_missing), robots with any."""
        return {robot: state.shown_missing(limit) for robot, state in self.robots.items()
                if state.missing}

    def duplicates(self, rows: np.ndarray) -> np.ndarray:
        """Return a mask of the rows (in arrival order) that repeat a stored or earlier one."""
        trial = {}  # robot -> a copy of its state that takes the kept rows of this batch
        mask = np.zeros(len(rows), dtype=bool)
        ids = rows[:, [ROBOT_COLUMN, SEQ_COLUMN]].astype(np.int64).tolist()
        for index, (robot, seq) in enumerate(ids):
            if robot not in trial:
                trial[robot] = self.robots.get(robot, RobotState()).copy()
            kind = trial[robot].kind(seq, rows[index])
            mask[index] = kind == DUPLICATE
            if not mask[index]:
                trial[robot].take(seq, rows[index], kind)
        return mask

    def record(self, rows: np.ndarray) -> None:
        """Account for rows that were stored, in store order (free of duplicates)."""
        robots = rows[:, ROBOT_COLUMN].astype(np.int64)
        seqs = rows[:, SEQ_COLUMN].astype(np.int64)
        for robot in np.unique(robots).tolist():
            state = self.robots.setdefault(robot, RobotState())
            mine = robots == robot
            if state.extend(seqs[mine], rows[mine]):  # the usual case, without a loop
                continue
            for seq, row in zip(seqs[mine].tolist(), rows[mine]):
                state.take(seq, row, state.kind(seq, row))
