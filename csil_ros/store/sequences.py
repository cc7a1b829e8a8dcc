"""
Per-robot sequence bookkeeping: which transitions are duplicates, how many were never received.

Each policy node numbers its transitions 0, 1, 2, ... in the row's ``seq`` column, and DDS
delivers one writer's messages in order, so a row whose seq is not above the robot's last
stored seq is a duplicate (a second publisher with the same robot id, or a row sent twice).
The one exception is seq 0 after a higher seq: the policy node restarted and counts from 0
again; its rows are kept and the restart is counted. (A restart after a session of a single
transition, seq 0 only, is indistinguishable from a duplicate of that row and is dropped.)
A seq above last + 1 means rows were lost on the way; ``gaps`` counts the missing rows.
"""

import numpy as np

ROBOT_COLUMN = 0  # column of the robot id in a transition row
SEQ_COLUMN = 1  # column of the policy node's transition counter
_EXACT = 2.0 ** 53  # float64 holds every integer below this exactly


def valid_ids(rows: np.ndarray) -> np.ndarray:
    """Return a mask of the rows whose robot and seq are non-negative integers below 2**53."""
    ids = rows[:, [ROBOT_COLUMN, SEQ_COLUMN]]
    return np.all((ids >= 0) & (ids < _EXACT) & (ids == np.floor(ids)), axis=1)


class RobotSequences:
    """Last stored seq, stored count, gaps and restarts per robot, rebuilt from the stored rows."""

    def __init__(self):
        """Start with no robot seen."""
        self.last = {}  # robot -> seq of its latest stored row
        self.count = {}  # robot -> stored rows
        self.gaps = {}  # robot -> seqs skipped between stored rows (rows never received)
        self.restarts = {}  # robot -> times its seq went back to 0

    def duplicates(self, rows: np.ndarray) -> np.ndarray:
        """Return a mask of the rows (in arrival order) that repeat a stored or earlier one."""
        pending = {}  # robot -> last seq among the rows of this batch kept so far
        mask = np.zeros(len(rows), dtype=bool)
        ids = rows[:, [ROBOT_COLUMN, SEQ_COLUMN]].astype(np.int64).tolist()
        for index, (robot, seq) in enumerate(ids):
            last = pending.get(robot, self.last.get(robot, -1))
            if seq <= last and not (seq == 0 and last > 0):
                mask[index] = True
            else:
                pending[robot] = seq
        return mask

    def record(self, rows: np.ndarray) -> None:
        """Account for rows that were stored, in store order (free of duplicates)."""
        robots = rows[:, ROBOT_COLUMN].astype(np.int64)
        seqs = rows[:, SEQ_COLUMN].astype(np.int64)
        for robot in np.unique(robots):
            robot = int(robot)
            mine = seqs[robots == robot]
            previous = np.concatenate(([self.last.get(robot, -1)], mine[:-1]))
            restart = (mine == 0) & (previous >= 0)
            step = mine - previous
            self.gaps[robot] = self.gaps.get(robot, 0) + int(
                np.sum(np.where(~restart & (step > 1), step - 1, 0)))
            self.restarts[robot] = self.restarts.get(robot, 0) + int(np.count_nonzero(restart))
            self.count[robot] = self.count.get(robot, 0) + len(mine)
            self.last[robot] = int(mine[-1])
