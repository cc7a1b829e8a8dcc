"""
The policy node's bookkeeping: observations, actions and episode events -> transitions.

No ROS here (the node feeds it; tests drive it directly). The robot publishes one message per
observation topic per control step, all stamped alike, and ``StampedObservations`` turns them
into observations. ``EpisodeTracker`` segments the stream of observations into episodes by
counting: an episode that the end event says took N steps has N + 1 observations, the last one
its final observation. DDS orders each topic but not the topics among themselves, so the end
event may arrive before or after the final observation, or even after the first observations
of the next episode (up to LATE_LIMIT): counting places them all the same. What contradicts the
count is counted as a resync, and nothing is recorded until the tracker is anchored at an
episode start again (``start``). Anchoring needs to know which observation is an episode's
first; the publication times the middleware gives (DDS source timestamps of the robot's
process) order the start event among the observations whatever order they were taken in, and
without them the observations counted since the last end event decide where they can.

A transition is (the observation an action was computed from, that action, the observation the
next action was computed from, or the episode's final observation). Its flags are known once
the next observation is known not to be the final one: when the end event has come, or when
LAG newer observations have (so an end event that trails the next episode's first observation
still flags it; one later than that leaves it unflagged, counted). An action computed from the
final observation (it only makes a lockstep bridge reset) is never recorded. Evaluation
episodes (``EvaluationSchedule``) act with the mode of the policy, carry the EVALUATION flag
and do not count as collected steps.
"""

from collections import Counter
from dataclasses import dataclass, field
import math

from csil_ros.contract import ContractError, LiveObservation, VectorizeError
from csil_ros.nodes.messages import EVALUATION, TERMINAL, transition_row, TRUNCATED
import numpy as np

EVALUATE, COLLECT, DONE = 'evaluation', 'collection', 'done'
LAG = 2  # newer observations that show an observation was not the final one of its episode
LATE_LIMIT = 4  # observations of the next episode an end event may trail and still be placed


class StampedObservations:
    """
    Complete observations from per-topic messages: one per header stamp every topic delivered.

    Messages wait here per stamp until each observation topic has one. A stamp equal to the
    newest complete one is a republication (a lockstep bridge repeats an episode's first
    observation for late subscribers), an older one is stale: neither is a new observation.
    """

    def __init__(self, compiled, depth: int = 8):
        """Assemble for a CompiledContract, keeping at most `depth` incomplete stamps."""
        self.compiled, self.depth = compiled, depth
        self.latest = None  # stamp of the newest complete observation
        self._pending = {}  # stamp -> [LiveObservation, topics delivered, refusal reason]
        self.counts = Counter()  # republished / stale / incomplete messages

    def add(self, topic: str, stamp: int, msg):
        """
        Take one message of an observation topic; return None or a complete observation.

        A complete observation is (stamp, float32 vector or None, reason): None with the
        reason when a message did not fit the contract or the values are not finite, so that
        the stamp still counts as an observation on which no command may be computed.
        """
        if self.latest is not None and stamp <= self.latest:
            self.counts['republished' if stamp == self.latest else 'stale'] += 1
            return None
        entry = self._pending.setdefault(stamp, [LiveObservation(self.compiled), set(), ''])
        live, delivered = entry[0], entry[1]
        try:
            live.update(topic, msg)
        except VectorizeError as err:
            entry[2] = entry[2] or f'{topic}: {err}'
        delivered.add(topic)
        if len(delivered) < len(self.compiled.observation_topics):
            if len(self._pending) > self.depth:
                self._drop(min(self._pending))
            return None
        for older in [s for s in self._pending if s <= stamp]:
            if older != stamp:
                self._drop(older)
        del self._pending[stamp]
        self.latest = stamp
        if entry[2]:
            return stamp, None, entry[2]
        try:
            observation = live.observation()
        except ContractError as err:
            return stamp, None, str(err)
        if not np.all(np.isfinite(observation)):
            return stamp, None, 'NaN or inf in the observation'
        return stamp, observation, ''

    def _drop(self, stamp):
        self.counts['incomplete'] += len(self._pending.pop(stamp)[1])


class EvaluationSchedule:
    """
    Which kind of episode comes next, from the collected step count (README, Protocol).

    With eval_every_steps > 0: a block of eval_episodes evaluation episodes first, then one
    after every eval_every_steps collected steps; collection stops exactly at each milestone
    (the rest of that episode is not recorded), so every robot reports a block at the same
    count. With max_env_steps > 0 collection stops there, a final block runs (if evaluating
    at all), and then nothing more is done.
    """

    def __init__(self, eval_every_steps: int, eval_episodes: int, max_env_steps: int):
        """Set the schedule; eval_episodes == 0 means no evaluation at all."""
        self.every = eval_every_steps if eval_episodes > 0 else 0
        self.episodes, self.max_steps = eval_episodes, max_env_steps
        self.next_block = 0  # collected steps at which the next block starts (with every > 0)
        self.left = 0  # evaluation episodes still to finish in the running block
        self.final_started = False  # the block after max_env_steps has begun

    def mode(self, collected: int) -> str:
        """Return EVALUATE, COLLECT or DONE for an episode that starts now."""
        if self.left or (self.every and collected >= self.next_block):
            return EVALUATE
        if self.max_steps and collected >= self.max_steps:
            return EVALUATE if self.every and not self.final_started else DONE
        return COLLECT

    def begin(self, mode: str, collected: int):
        """Note that an episode of `mode` started (its first action) at `collected` steps."""
        if mode != EVALUATE or self.left:
            return
        self.left = self.episodes
        if self.every:
            self.next_block = (collected // self.every + 1) * self.every
        if self.max_steps and collected >= self.max_steps:
            self.final_started = True

    def finished(self, mode: str):
        """Note that a recorded episode of `mode` ended."""
        if mode == EVALUATE and self.left:
            self.left -= 1

    def limit(self) -> float:
        """Return the collected count at which collection stops for now."""
        caps = [self.next_block] if self.every else []
        caps += [self.max_steps] if self.max_steps else []
        return min(caps, default=math.inf)


@dataclass(frozen=True)
class Decision:
    """How to act on the newest observation."""

    mode: str  # EVALUATE (mode action), COLLECT (sampled action) or DONE (send nothing)
    record: bool  # the action becomes a transition (else it only keeps the robot going)
    first: bool  # the observation is the first of an episode (a safe point for a swap)


@dataclass
class _Entry:
    """One observation and what was done with it."""

    observation: np.ndarray  # float32; None when no command may be computed from it
    action: np.ndarray = None  # in [-1, 1], once one was computed from this observation
    version: int = 0  # weights version of that action
    mode: str = None  # the decision's mode for that action
    passed: bool = False  # superseded or refused without an action: never an action source
    sent: int = None  # publication time (ns) of the message that completed it; None: unknown
    cut: bool = False  # the safe behaviour came after its action: no transition from it


@dataclass
class _Episode:
    """The episode being observed."""

    number: int  # None until a start or end event names it
    mode: str = None  # EVALUATE or COLLECT, fixed by the action on its first observation
    recorded: bool = True  # False once its first observation went without an action
    entries: dict = field(default_factory=dict)  # step -> _Entry, only those still needed
    count: int = 0  # observations so far
    steps: int = None  # from the end event: observation `steps` is the final one
    end: dict = None  # the end event's fields
    pending: int = None  # step of the recorded action whose transition has not gone out
    held: list = field(default_factory=list)  # transitions waiting for the episode number
    version: int = 0  # weights version of its latest action


class EpisodeTracker:
    """
    Observations, actions and episode events in; transition rows and episode reports out.

    ``observation`` for each new observation, ``decision`` before acting on it, ``acted``
    after a command was sent, ``start`` and ``end`` for the episode events; ``rows`` and
    ``reports`` collect what is ready to publish (the caller empties them).

    `first_observation_starts_episode`: the first observation is the first of an episode, as
    with a lockstep bridge, which does not move before the first command and repeats its first
    observation until then. Otherwise (a robot that runs on its own) nothing is recorded until
    an episode start is seen.
    """

    def __init__(self, robot: int, schedule: EvaluationSchedule,
                 first_observation_starts_episode: bool):
        """Start with no observation; seq counts this tracker's transitions from 0."""
        self.robot, self.schedule = robot, schedule
        self.seq = 0  # the next transition's seq
        self.collected = 0  # collection transitions published (evaluation ones not counted)
        self.anchored = first_observation_starts_episode  # episode boundaries are known
        self.episode = None  # the open _Episode; None between episodes or when not anchored
        self.next_number = None  # number of the episode the next observation opens
        self.ended_mode = None  # mode of the episode that closed last
        self.latest = None  # the newest _Entry
        self.before_latest = None  # the _Entry before it
        self.last_acted = None  # the newest _Entry with an action
        self.since_end = 0  # new observations since the last end event (or since starting)
        self.seen_end = False
        self.rows, self.reports = [], []
        self.counts = Counter()  # resyncs, invalid observations, dropped transitions, ...
        self.problem = ''  # the latest resync's reason

    def observation(self, observation, sent: int = None):
        """
        Count a new observation: a float32 vector, or None if no command may use it.

        `sent`: its publication time in ns, on the clock of the episode events' `sent`.
        """
        self.since_end += 1
        previous = self.latest
        if previous is not None and previous.action is None and not previous.passed:
            self._pass(previous)
        self.before_latest = previous
        self.latest = entry = _Entry(observation, sent=sent)
        if observation is None:
            self.counts['invalid_observations'] += 1
            self._pass(entry)
        if not self.anchored:
            return
        if self.episode is None:
            self.episode = _Episode(self.next_number)
        episode = self.episode
        episode.entries[episode.count] = entry
        episode.count += 1
        if entry.passed and episode.count == 1:
            self._unrecord(episode)
        self._advance(episode)

    def decision(self):
        """Return how to act on the newest observation, or None if none may be acted on."""
        entry = self.latest
        if entry is None or entry.action is not None or entry.passed:
            return None
        episode = self.episode
        if not self.anchored or episode is None:  # not recording, or the final observation
            if self.schedule.mode(self.collected) == DONE:
                return Decision(DONE, False, False)
            mode = (self.ended_mode if self.anchored else None) or COLLECT
            return Decision(mode, False, not self.anchored)
        first = episode.count == 1
        mode = episode.mode or self.schedule.mode(self.collected)
        if mode == DONE:
            return Decision(DONE, False, first)
        record = episode.recorded and (mode == EVALUATE
                                       or self.collected < self.schedule.limit())
        return Decision(mode, record, first)

    def acted(self, decision: Decision, action, version: int):
        """Record the action computed (and sent) from the newest observation."""
        entry = self.latest
        entry.action, entry.version = np.asarray(action, dtype=np.float32), int(version)
        entry.mode = decision.mode
        self.last_acted = entry
        episode = self.episode
        if not self.anchored or episode is None:
            return
        episode.version = entry.version
        if episode.mode is None:
            episode.mode = decision.mode
            self.schedule.begin(decision.mode, self.collected)
        if episode.recorded and episode.pending is None:
            episode.pending = episode.count - 1
        self._advance(episode)

    def interrupt(self):
        """
        Note that the safe behaviour answered instead of the policy (a bad or stale observation).

        No action is computed from the newest observation any more, and the transition of the
        latest action is dropped (counted): what followed it was not that action's doing, or
        not observed. Recording resumes with the next action.
        """
        entry = self.latest
        if entry is not None and entry.action is None and not entry.passed:
            self._pass(entry)
        if self.last_acted is not None and not self.last_acted.cut:
            self.last_acted.cut = True
            self.counts['interrupted'] += 1

    def start(self, number: int, sent: int = None):
        """Take a start event for episode `number`, published at `sent` ns (None: unknown)."""
        if not self.anchored:
            self._anchor(number, sent)
            return
        episode = self.episode
        if episode is None:
            if self.next_number is not None and number != self.next_number:
                self.counts['renumbered'] += 1
            self.next_number = number
        elif episode.steps is not None:
            self._resync(f'start of episode {number} before the final observation of episode '
                         f'{episode.number}')
        elif episode.number is None and episode.count <= 1:
            self._name(episode, number)
        elif episode.number != number:
            self._resync(f'start of episode {number} during episode {episode.number} '
                         f'(observation {episode.count})')

    def end(self, number: int, steps: int, terminated: bool, fields: dict):
        """Take an end event: episode `number` took `steps` steps (fields: the whole event)."""
        self.since_end, self.seen_end = 0, True
        if not self.anchored:
            return
        episode = self.episode
        if episode is None:
            self._resync(f'end of episode {number} before any of its observations')
        elif episode.steps is not None:
            self._resync(f'a second end event for episode {episode.number}')
        elif episode.number is not None and episode.number != number:
            self._resync(f'end of episode {number} during episode {episode.number}')
        elif episode.count > steps + 1 + LATE_LIMIT:
            self._resync(f'end of episode {number} after {steps} steps, but '
                         f'{episode.count} observations arrived')
        else:
            late = [episode.entries.pop(s) for s in range(steps + 1, episode.count)]
            if late:
                self._trail(episode, steps)
            episode.steps, episode.end = steps, dict(fields, terminated=bool(terminated))
            self._name(episode, number)
            self._advance(episode)
            if late:
                self._reopen(number + 1, late)

    def _trail(self, episode, steps):
        """Cut an episode whose end event came after observations of the next one."""
        self.counts['late_end_events'] += 1
        episode.count = steps + 1
        if episode.pending is not None and episode.pending >= steps:
            # The last transition already went out as not final: its flags are lost.
            self.counts['late_end_mislabelled'] += 1
            episode.pending = None

    def _reopen(self, number, entries):
        """Open episode `number` with observations first counted in the previous one."""
        self.episode = episode = _Episode(number, entries=dict(enumerate(entries)),
                                          count=len(entries))
        first = entries[0]
        if first.action is None and not first.passed:
            return  # its first action is still to come
        mode = self.schedule.mode(self.collected)
        if first.action is None or first.mode != mode:
            self._unrecord(episode)  # acted on as part of the previous episode's mode
            return
        episode.mode, episode.pending = mode, 0
        episode.version = max(e.version for e in entries if e.action is not None)
        self.schedule.begin(mode, self.collected)
        self._advance(episode)

    def _name(self, episode, number):
        """Give `episode` its number and publish the transitions that waited for it."""
        episode.number = number
        for item in episode.held:
            self._publish(number, episode.mode, item)
        episode.held.clear()

    def _anchor(self, number, sent):
        """Find the first observation of episode `number` from a start event, if certain."""
        latest, before = self.latest, self.before_latest
        if sent is not None and latest is not None and latest.sent is not None:
            # The start event is published right before the first observation.
            if latest.sent < sent:
                self.anchored, self.next_number = True, number
            elif before is None or (before.sent is not None and before.sent < sent):
                self._anchor_at_latest(number)
            else:  # the start event came after two or more of its episode's observations
                self.counts['anchor_retries'] += 1
            return
        # The bridge publishes (final observation, end event) together and (start event,
        # first observation) together, once the final one was answered. So 0 observations
        # since the end: the next is the first; 2: the newest is; 1: either.
        if self.since_end == 0:
            self.anchored, self.next_number = True, number
        elif self.since_end == 2 and self.seen_end:
            self._anchor_at_latest(number)
        else:
            self.counts['anchor_retries'] += 1

    def _anchor_at_latest(self, number):
        """Anchor with the newest observation as the first of episode `number`."""
        self.anchored = True
        self.episode = episode = _Episode(number, entries={0: self.latest}, count=1)
        if self.latest.action is not None or self.latest.passed:
            self._unrecord(episode)

    def _pass(self, entry):
        entry.passed = True
        episode = self.episode
        if (episode is not None and episode.mode is None and episode.count == 1
                and episode.entries.get(0) is entry):
            self._unrecord(episode)

    def _unrecord(self, episode):
        """Record none of `episode`: its first observation went without an action."""
        episode.recorded, episode.mode, episode.pending = False, COLLECT, None

    def _resync(self, reason):
        self.counts['resyncs'] += 1
        self.problem = reason
        self.anchored, self.episode = False, None

    def _advance(self, episode):
        """Publish every transition of `episode` whose next observation and flags are known."""
        while episode.pending is not None:
            i = j = episode.pending
            while True:
                j += 1
                if j >= episode.count:
                    return self._close_if_final(episode)
                if episode.steps is not None and j == episode.steps:
                    self._transition(episode, i, j, TERMINAL if episode.end['terminated']
                                     else TRUNCATED)
                    episode.pending = None
                    return self._close_if_final(episode)
                entry = episode.entries[j]
                if entry.action is not None:
                    break
                if not entry.passed:
                    return None  # the newest observation: an action may still come
            if episode.steps is None and episode.count - 1 - j < LAG:
                return None  # j may still turn out to be the final observation
            self._transition(episode, i, j, 0)
            episode.pending = j
        return self._close_if_final(episode)

    def _transition(self, episode, i, j, flags):
        entry, following = episode.entries[i], episode.entries[j]
        if entry.cut:
            self.counts['dropped_interrupted'] += 1
            return
        if following.observation is None:
            self.counts['dropped_invalid_final'] += 1
            return
        if episode.mode == EVALUATE:
            flags |= EVALUATION
        item = (i, entry.version, flags, entry.observation, entry.action, following.observation)
        if episode.number is None:
            episode.held.append(item)
        else:
            self._publish(episode.number, episode.mode, item)

    def _publish(self, number, mode, item):
        if mode == COLLECT:
            if self.collected >= self.schedule.limit():
                self.counts['dropped_beyond_limit'] += 1
                return
            self.collected += 1
        step, version, flags, observation, action, following = item
        self.rows.append(transition_row(self.robot, self.seq, number, step, version, flags,
                                        observation, action, following))
        self.seq += 1

    def _close_if_final(self, episode):
        if episode.steps is None or episode.count < episode.steps + 1:
            # Kept: from the pending action on, and the last few (a late end event).
            keep = min(episode.count - 1 if episode.pending is None else episode.pending,
                       episode.count - 1 - LATE_LIMIT)
            for step in [s for s in episode.entries if s < keep]:
                del episode.entries[step]
            return None
        self.episode, self.ended_mode = None, episode.mode
        self.next_number = episode.number + 1
        if not episode.recorded or episode.mode is None:
            self.counts['unrecorded_episodes'] += 1
            return None
        self.schedule.finished(episode.mode)
        end = episode.end
        self.reports.append({
            'robot': self.robot, 'episode': episode.number,
            'evaluation': episode.mode == EVALUATE, 'success': end.get('success'),
            'return': end.get('return'), 'steps': episode.steps,
            'policy_version': episode.version, 'env_steps': self.collected})
        return None
