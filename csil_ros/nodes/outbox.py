"""
Messages held until their topic has a reader, and transitions kept until the replay stored them.

A VOLATILE message published before any subscriber matched is lost: a policy node whose first
transitions are ready before discovery found the replay node (seen with a short pretraining)
holds them and sends them in order once a reader matched (Outbox).

A transition published to a replay node that then dies (kill -9) is lost as well, and DDS
keeps publishing to a dead reader until its lease runs out. TransitionOutbox therefore keeps
every published row until /csil/replay/status acknowledges it: the status gives, per robot,
the last stored seq of the robot's current session and the missing seq ranges below it
(csil_ros/store/sequences.py), so a row is stored when its seq is at most that last seq and in
no missing range. Unacknowledged rows are sent again, in seq order and before any newer row:

* all of them when the status comes from a new replay instance (a restarted node: what was in
  flight to the dead one, and what went to it before DDS noticed, is lost);
* each one that stayed unacknowledged through RESEND_AFTER_STATUSES statuses of the same
  instance since it was last sent (lost another way, e.g. sent in the moment after a restart
  before the new reader matched). The replay node answers every status period (1 s by
  default), and a row usually reaches it within milliseconds, so waiting for five statuses
  rarely resends one that was only slow; a resent row that was stored is dropped there as a
  duplicate. A resend at a status that acknowledges nothing doubles the wait (up to
  MAX_RESEND_AFTER) and any acknowledgement resets it, so a replay node that refuses the rows
  (another layout) is not flooded.

The replay node stores a resent row that fills a gap (it gets a later replay_seq), and the
learner reads by replay_seq, so each transition is counted once.
"""

from collections import Counter, deque

RESEND_AFTER_STATUSES = 5  # replay statuses without an acknowledgement before a row goes again
MAX_RESEND_AFTER = 60  # statuses: the longest wait, reached while resending brings no ack


class Outbox:
    """Items for one publisher, converted to messages when they go out; at most `limit` held."""

    def __init__(self, publisher, convert, limit: int):
        """Hold items for `publisher`; convert(item) returns the message to publish."""
        self.publisher, self.convert, self.limit = publisher, convert, limit
        self.held = deque()
        self.dropped = 0  # oldest items dropped while nobody read the topic

    def send(self, items):
        """Queue `items` and publish everything held if the topic has a subscriber."""
        self.held.extend(items)
        if self.held and self.publisher.get_subscription_count() == 0:
            while len(self.held) > self.limit:
                self.held.popleft()
                self.dropped += 1
            return
        while self.held:
            self._publish(self.held.popleft())

    def _publish(self, item):
        self.publisher.publish(self.convert(item))


def _seq(row) -> int:
    return int(row[1])  # the policy node's transition counter (csil_ros/nodes/README.md)


def _in_ranges(seq: int, ranges) -> bool:
    return any(first <= seq <= last for first, last in ranges)


class TransitionOutbox(Outbox):
    """An Outbox of one robot's transition rows that resends what the replay lost (module doc)."""

    def __init__(self, publisher, convert, limit: int, robot: int,
                 resend_after: int = RESEND_AFTER_STATUSES):
        """Hold rows as Outbox does; keep at most `limit` published, unacknowledged ones too."""
        super().__init__(publisher, convert, limit)
        self.robot, self.resend_after = str(int(robot)), int(resend_after)
        self.wait = self.resend_after  # statuses; doubles while resending brings no ack
        self.sent = deque()  # [row, statuses seen when it was last sent], in publication order
        self.top = -1  # highest seq published
        self.instance = None  # the replay instance of the latest status
        self.statuses = 0  # statuses taken
        self.counts = Counter()  # acknowledged, resent, replay_restarts, dropped_unacknowledged

    def _publish(self, item):
        super()._publish(item)
        self.sent.append([item, self.statuses])
        self.top = max(self.top, _seq(item))
        while len(self.sent) > self.limit:
            self.sent.popleft()
            self.counts['dropped_unacknowledged'] += 1

    def acknowledge(self, status: dict):
        """Take a /csil/replay/status: forget the rows it stored, resend those it lost."""
        try:
            instance = str(status['instance'])
            last = int(status['per_robot_last_seq'].get(self.robot, -1))
            missing = [(int(first), int(end)) for first, end in
                       status.get('per_robot_missing', {}).get(self.robot, [])]
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f'not a replay status: {err!r}') from None
        restarted = self.instance is not None and instance != self.instance
        self.instance = instance
        self.counts['replay_restarts'] += restarted
        if last > self.top:
            return  # a session of an earlier run with this robot id (seq went back to 0)
        self.statuses += 1
        kept, again, acknowledged = deque(), [], self.counts['acknowledged']
        for entry in self.sent:
            seq = _seq(entry[0])
            if seq <= last and not _in_ranges(seq, missing):
                self.counts['acknowledged'] += 1
            elif restarted or self.statuses - entry[1] >= self.wait:
                again.append(entry[0])
            else:
                kept.append(entry)
        self.sent = kept
        if self.counts['acknowledged'] > acknowledged or restarted:
            self.wait = self.resend_after
        elif again:  # a replay that stores none of them (another layout?): not every time
            self.wait = min(2 * self.wait, MAX_RESEND_AFTER)
        if again:
            again.sort(key=_seq)
            self.held.extendleft(reversed(again))  # before the rows never sent: seq order
            self.counts['resent'] += len(again)
            self.send(())

    def diagnostics(self) -> dict:
        """Return the counts for /diagnostics."""
        return {'unacknowledged_transitions': len(self.sent),
                'acknowledged_transitions': self.counts['acknowledged'],
                'resent_transitions': self.counts['resent'],
                'replay_restarts_seen': self.counts['replay_restarts'],
                'dropped_unacknowledged_transitions': self.counts['dropped_unacknowledged']}
