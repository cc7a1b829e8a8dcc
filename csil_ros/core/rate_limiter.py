"""
The learner's samples-per-insert limiter (Reverb's SampleToInsertRatio, one-sided).

With r = updates_per_transition, m = min_online_transitions and I online transitions inserted,
the learner may have done

    allowed(I) = 0                          if I < m
               = floor(r * (I - m + 1))     otherwise

updates: the first update comes with the m-th transition, then one update per 1 / r
transitions, which is exactly what the single-process reference loop does (insert, then update
once the buffer holds m). The bound is hard on the update side: ``await_can_update`` blocks the
worker thread while ``updates >= allowed(inserts)``, so the learner never reuses its data more
than r updates per transition. The insert side never blocks (the control loop of a robot must
not wait for a learner); instead the limiter says how far inserts may run ahead:

    needed(u)       = m - 1 + ceil(u / r)   inserts at which the u-th update becomes allowed
    accept_until(u) = needed(u + 1) + insert_tolerance

is the number of transitions after which the learner, at u updates, would fall behind its
ratio by more than ``insert_tolerance`` transitions: a lockstep producer collects while its
count is below it, and with tolerance 0 alternates strictly with the learner (before the first
update, with r = 1: m transitions). The limiter itself never refuses an insert; the achieved
ratio of a producer that does not pace is ``updates / (inserts - m + 1)``.
"""

import math
import threading
import time

# Added before flooring so that r * n lands on the integer it means (0.1 * 30 = 3.0000000000000004
# and 0.3 * 10 = 2.9999999999999996 in binary floating point).
_EPSILON = 1e-9


class RateLimiter:
    """Thread-safe update/insert counter with a blocking wait for the update side."""

    def __init__(self, updates_per_transition: float, min_online_transitions: int,
                 insert_tolerance: int = 0, inserts: int = 0, updates: int = 0):
        """Start from the given counts (a resumed learner passes its checkpoint's)."""
        if not updates_per_transition > 0.0 or math.isinf(updates_per_transition):
            raise ValueError(f'updates_per_transition must be finite and > 0, '
                             f'got {updates_per_transition}')
        if min_online_transitions < 1:
            raise ValueError(f'min_online_transitions must be >= 1, got {min_online_transitions}')
        if insert_tolerance < 0:
            raise ValueError(f'insert_tolerance must be >= 0, got {insert_tolerance}')
        self.ratio = float(updates_per_transition)
        self.min_inserts = int(min_online_transitions)
        self.insert_tolerance = int(insert_tolerance)
        self._inserts, self._updates = int(inserts), int(updates)
        self._closed = False
        self._condition = threading.Condition()

    def allowed_updates(self, inserts: int) -> int:
        """Return how many updates `inserts` transitions allow in total."""
        if inserts < self.min_inserts:
            return 0
        return math.floor(self.ratio * (inserts - self.min_inserts + 1) + _EPSILON)

    def inserts_needed(self, updates: int) -> int:
        """Return the least insert count that allows `updates` updates (>= 1)."""
        return self.min_inserts - 1 + max(1, math.ceil(updates / self.ratio - _EPSILON))

    @property
    def inserts(self) -> int:
        """Return the transitions counted so far."""
        return self._inserts

    @property
    def updates(self) -> int:
        """Return the updates counted so far."""
        return self._updates

    @property
    def closed(self) -> bool:
        """Return whether close() was called."""
        return self._closed

    def insert(self, count: int = 1) -> None:
        """Count `count` new transitions and wake a waiting worker; never blocks."""
        if count <= 0:
            return
        with self._condition:
            self._inserts += count
            self._condition.notify_all()

    def can_update(self) -> bool:
        """Return whether one more update is allowed now."""
        with self._condition:
            return self._updates < self.allowed_updates(self._inserts)

    def await_can_update(self, timeout: float = None) -> bool:
        """
        Block until one more update is allowed; return False on timeout or close().

        The caller then updates and calls updated(); only one thread should update.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._condition:
            while not self._closed and self._updates >= self.allowed_updates(self._inserts):
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0.0:
                    return False
                self._condition.wait(left)
            return not self._closed

    def updated(self, count: int = 1) -> None:
        """Count `count` updates done."""
        with self._condition:
            self._updates += count

    def accept_until(self) -> int:
        """Return the insert count beyond which the learner falls behind by > insert_tolerance."""
        with self._condition:
            return self.inserts_needed(self._updates + 1) + self.insert_tolerance

    def close(self) -> None:
        """Release every waiter now and for good (await_can_update returns False)."""
        with self._condition:
            self._closed = True
            self._condition.notify_all()

    def state(self) -> dict:
        """Return the counts, for a checkpoint."""
        with self._condition:
            return {'inserts': self._inserts, 'updates': self._updates}
