"""
The policy node's bookkeeping (csil_ros/nodes/episodes.py) driven message by message.

A small stand-in plays what a lockstep bridge publishes, in every order DDS may deliver it:
the end event before or after the final observation, the start event before or after the first
observation; it answers each observation as the node does. Observation k of the run is the
vector full of k, so every transition says which observations it joined.
"""

from csil_ros.contract import compile_contract, load_contract
from csil_ros.nodes.episodes import (COLLECT, DONE, EpisodeTracker, EVALUATE,
                                     EvaluationSchedule, StampedObservations)
from csil_ros.nodes.messages import EVALUATION, split_rows, TERMINAL, TRUNCATED
from csil_ros.nodes.paths import config_file
import numpy as np
import pytest
from sim_bridge.messages import StateMessages
from sim_bridge.tasks import make_task

OBS_DIM, ACTION_DIM = 16, 3


def vector(k):
    """Return observation number k of a run."""
    return np.full(OBS_DIM, k, dtype=np.float32)


class Bridge:
    """Plays a lockstep bridge's messages into a tracker and answers like the policy node."""

    def __init__(self, tracker, end_first=False, start_first=True, announce=True, sent=False):
        """Order of the end event vs the final observation and start event vs the first one."""
        self.tracker, self.end_first, self.start_first = tracker, end_first, start_first
        self.announce = announce  # False: the node missed this start event (started later)
        self.sent = sent  # give each message its publication time, as DDS source timestamps do
        self.clock = 0  # publications so far: the publication time of the next one
        self.count = 0  # observations published
        self.version = 1
        self.decisions = []  # (observation value, Decision) of every command sent

    def publication_time(self):
        """Return the publication time of the next message (None: not given)."""
        self.clock += 1
        return self.clock if self.sent else None

    def observe(self, invalid=False, sent=None):
        """Publish the next observation; `invalid`: one no command may be computed from."""
        sent = self.publication_time() if sent is None else sent
        self.tracker.observation(None if invalid else vector(self.count), sent)
        self.count += 1

    def answer(self):
        """Act on the newest observation as the node does; return the Decision or None."""
        decision = self.tracker.decision()
        if decision is None or decision.mode == DONE:
            return None
        self.tracker.acted(decision, np.full(ACTION_DIM, 0.5), self.version)
        self.decisions.append((self.count - 1, decision))
        return decision

    def episode(self, number, steps, terminated=False, skip=()):
        """Run one episode of `steps` steps; `skip`: steps left unanswered (a timer's view)."""
        # Taken in the order the flags say, stamped in the order the bridge publishes.
        start_sent, first_sent = self.publication_time(), self.publication_time()
        if self.start_first and self.announce:
            self.tracker.start(number, start_sent)
        self.observe(sent=first_sent)
        if not self.start_first and self.announce:
            self.tracker.start(number, start_sent)
        end = {'event': 'end', 'episode': number, 'success': True, 'return': 1.5,
               'terminated': terminated, 'truncated': not terminated, 'steps': steps}
        for step in range(steps + 1):
            if step:
                if step == steps and self.end_first:
                    self.tracker.end(number, steps, terminated, end)
                self.observe(sent=self.publication_time())
                if step == steps and not self.end_first:
                    self.tracker.end(number, steps, terminated, end)
            if step not in skip:
                self.answer()
        self.announce = True

    def take(self):
        """Return (columns, observation, action, next_observation) of the rows so far."""
        rows = np.stack(self.tracker.rows) if self.tracker.rows else np.zeros((0, 41))
        return split_rows(rows, OBS_DIM, ACTION_DIM)


def tracker(every=0, episodes=0, max_steps=0, first_starts=True, robot=7):
    """Return an EpisodeTracker with the given evaluation schedule."""
    return EpisodeTracker(robot, EvaluationSchedule(every, episodes, max_steps), first_starts)


@pytest.mark.parametrize('end_first', [False, True])
@pytest.mark.parametrize('start_first', [False, True])
def test_transitions_chain_observations_in_every_arrival_order(end_first, start_first):
    bridge = Bridge(tracker(), end_first, start_first)
    for number in range(3):
        bridge.episode(number, 4, terminated=number == 1)
    columns, obs, action, following = bridge.take()
    assert columns['seq'].tolist() == list(range(12))
    assert set(columns['robot']) == {7.0}
    assert columns['episode'].tolist() == [0] * 4 + [1] * 4 + [2] * 4
    assert columns['step'].tolist() == [0, 1, 2, 3] * 3
    # Episode n has observations 5n .. 5n + 4; the action on the final one is not recorded.
    first = np.array([5 * e + s for e in range(3) for s in range(4)], dtype=np.float32)
    np.testing.assert_array_equal(obs[:, 0], first)
    np.testing.assert_array_equal(following[:, 0], first + 1)
    np.testing.assert_array_equal(action, 0.5)
    flags = [0, 0, 0, TRUNCATED, 0, 0, 0, TERMINAL, 0, 0, 0, TRUNCATED]
    assert columns['flags'].tolist() == flags
    assert [r['episode'] for r in bridge.tracker.reports] == [0, 1, 2]
    assert bridge.tracker.reports[0] == {
        'robot': 7, 'episode': 0, 'evaluation': False, 'success': True, 'return': 1.5,
        'steps': 4, 'policy_version': 1, 'env_steps': 4}
    assert bridge.tracker.counts['resyncs'] == 0


def test_a_transition_goes_out_once_its_next_observation_is_known_not_final():
    bridge = Bridge(tracker())
    bridge.tracker.start(0)
    for _ in range(3):
        bridge.observe()
        bridge.answer()
    assert bridge.tracker.rows == []  # observation 1 might be the final one: its end late
    bridge.observe()
    assert len(bridge.tracker.rows) == 1  # observations 2 and 3 exist: 1 was not final
    bridge.answer()
    bridge.tracker.end(0, 3, False, {})
    columns, obs, _, following = bridge.take()
    assert columns['flags'].tolist() == [0, 0, TRUNCATED]
    assert following[:, 0].tolist() == [1, 2, 3]


@pytest.mark.parametrize('end_first', [False, True])
def test_the_first_episode_is_held_until_an_event_names_it(end_first):
    bridge = Bridge(tracker(), announce=False)  # started after the bridge's first start event
    for _ in range(3):
        bridge.observe()
        bridge.answer()
    assert bridge.tracker.rows == []
    bridge = Bridge(tracker(), end_first=end_first, announce=False)
    bridge.episode(5, 3)
    columns = bridge.take()[0]
    assert columns['episode'].tolist() == [5, 5, 5]
    assert columns['seq'].tolist() == [0, 1, 2]
    assert columns['step'].tolist() == [0, 1, 2]
    bridge.episode(6, 2)
    assert bridge.take()[0]['episode'].tolist() == [5, 5, 5, 6, 6]


def test_unanswered_and_refused_observations_are_skipped():
    # A timer that missed observation 2 and a NaN observation 4 (no command computed from it):
    # the action on 1 is followed by the one on 3, that on 3 by the one on 5.
    bridge = Bridge(tracker())
    bridge.tracker.start(0)
    for step in range(7):
        bridge.observe(invalid=step == 4)
        if step == 6:
            bridge.tracker.end(0, 6, False, {'success': False, 'return': 0.0})
        if step != 2:
            bridge.answer()
    columns, obs, _, following = bridge.take()
    assert obs[:, 0].tolist() == [0, 1, 3, 5]
    assert following[:, 0].tolist() == [1, 3, 5, 6]
    assert columns['step'].tolist() == [0, 1, 3, 5]
    assert columns['flags'].tolist() == [0, 0, 0, TRUNCATED]
    assert bridge.tracker.counts['invalid_observations'] == 1


def test_an_invalid_final_observation_drops_the_last_transition():
    bridge = Bridge(tracker())
    bridge.tracker.start(0)
    bridge.observe()
    bridge.answer()
    bridge.observe()
    bridge.answer()
    bridge.tracker.end(0, 2, False, {})
    bridge.observe(invalid=True)
    assert bridge.take()[0]['step'].tolist() == [0]
    assert bridge.tracker.counts['dropped_invalid_final'] == 1
    assert bridge.tracker.decision() is None  # nothing is computed from it


def test_an_episode_whose_first_observation_got_no_command_is_not_recorded():
    bridge = Bridge(tracker())
    bridge.episode(0, 3, skip={0})  # e.g. no weights yet while a realtime robot moved on
    bridge.episode(1, 3)
    columns = bridge.take()[0]
    assert columns['episode'].tolist() == [1, 1, 1]
    assert columns['seq'].tolist() == [0, 1, 2]
    assert [r['episode'] for r in bridge.tracker.reports] == [1]
    assert bridge.tracker.counts['unrecorded_episodes'] == 1


def test_evaluation_blocks_and_max_env_steps_follow_the_protocol():
    # Blocks of 2 evaluation episodes at 0, 150 and (final) 300 collected steps; 100-step
    # episodes; collection stops exactly at each milestone.
    bridge = Bridge(tracker(every=150, episodes=2, max_steps=300))
    modes = []
    for number in range(10):
        bridge.episode(number, 100)
        modes.append(bridge.decisions[-1][1].mode)
    assert modes == [EVALUATE] * 2 + [COLLECT] * 2 + [EVALUATE] * 2 + [COLLECT] * 2 + \
        [EVALUATE] * 2
    reports = bridge.tracker.reports
    assert [r['evaluation'] for r in reports] == [m == EVALUATE for m in modes]
    assert [r['env_steps'] for r in reports] == [0, 0, 100, 150, 150, 150, 250, 300, 300, 300]
    columns = bridge.take()[0]
    evaluation = (columns['flags'].astype(int) & EVALUATION) > 0
    assert evaluation.sum() == 600 and (~evaluation).sum() == 300
    assert bridge.tracker.collected == 300
    assert bridge.tracker.counts['dropped_beyond_limit'] == 100
    # Every action of an evaluation episode was a mode action, and after the final block
    # nothing is sent any more.
    sent = len(bridge.decisions)
    bridge.tracker.start(10)
    bridge.observe()
    assert bridge.tracker.decision().mode == DONE
    assert bridge.answer() is None and len(bridge.decisions) == sent


def test_max_env_steps_without_evaluation_stops_collecting():
    bridge = Bridge(tracker(max_steps=150))
    bridge.episode(0, 100)
    bridge.episode(1, 100)
    assert bridge.tracker.collected == 150
    assert [r['env_steps'] for r in bridge.tracker.reports] == [100, 150]
    bridge.tracker.start(2)
    bridge.observe()
    assert bridge.tracker.decision().mode == DONE


def test_an_evaluation_episode_that_is_not_recorded_is_run_again():
    bridge = Bridge(tracker(every=1000, episodes=1))
    bridge.episode(0, 3, skip={0})
    bridge.episode(1, 3)
    assert [(r['episode'], r['evaluation']) for r in bridge.tracker.reports] == [(1, True)]
    bridge.episode(2, 3)
    assert bridge.tracker.reports[-1]['evaluation'] is False


@pytest.mark.parametrize('end_first', [False, True])
def test_a_tracker_that_starts_mid_run_anchors_at_an_episode_start(end_first):
    bridge = Bridge(tracker(first_starts=False), end_first=end_first)
    bridge.tracker.observation(vector(99))  # joined in the middle of an episode
    bridge.answer()
    bridge.tracker.end(3, 50, False, {})
    bridge.episode(4, 3)
    bridge.episode(5, 2)
    columns, obs, _, _ = bridge.take()
    assert columns['episode'].tolist() == [4, 4, 4, 5, 5]
    assert obs[:, 0].tolist() == [0, 1, 2, 4, 5]


@pytest.mark.parametrize('start_first', [False, True])
@pytest.mark.parametrize('end_first', [False, True])
def test_publication_times_anchor_at_the_first_episode_start(end_first, start_first):
    # A node that takes the events of one wait before the observations sees (end event, final
    # observation) then (start event, first observation): one observation since the end,
    # which counting cannot place. Publication times place the start event in every order.
    bridge = Bridge(tracker(first_starts=False), end_first=end_first, start_first=start_first,
                    sent=True)
    bridge.observe()  # joined in the middle of an episode
    bridge.answer()
    final = bridge.publication_time()  # the end event is published after it
    if end_first:
        bridge.tracker.end(3, 50, False, {})
    bridge.observe(sent=final)
    if not end_first:
        bridge.tracker.end(3, 50, False, {})
    bridge.episode(4, 3)
    bridge.episode(5, 2)
    assert bridge.tracker.counts['anchor_retries'] == 0
    columns, obs, _, _ = bridge.take()
    assert columns['episode'].tolist() == [4, 4, 4, 5, 5]
    assert obs[:, 0].tolist() == [2, 3, 4, 6, 7]


def test_a_start_event_after_two_of_its_observations_waits_for_the_next_one():
    track = tracker(first_starts=False)
    track.observation(vector(0), sent=7)
    track.observation(vector(1), sent=8)
    track.start(1, sent=6)  # the newest is not the episode's first: which one was is lost
    assert not track.anchored and track.counts['anchor_retries'] == 1
    track.end(1, 9, False, {})
    track.start(2, sent=20)  # nothing published after it yet: the next observation is first
    track.observation(vector(2), sent=21)
    assert track.anchored and track.episode.number == 2 and track.episode.count == 1


def test_a_start_after_an_ambiguous_count_waits_for_the_next_one():
    track = tracker(first_starts=False)
    track.observation(vector(0))
    track.end(0, 9, False, {})
    track.observation(vector(1))  # the final observation, or the next episode's first?
    track.start(1)
    assert not track.anchored and track.counts['anchor_retries'] == 1
    # The newest observation followed the end and one more: certainly the first.
    track.end(1, 9, False, {})
    track.observation(vector(2))
    track.observation(vector(3))
    track.start(2)
    assert track.anchored and track.episode.number == 2 and track.episode.count == 1


def test_contradicting_events_resync_and_record_nothing_until_anchored():
    bridge = Bridge(tracker())
    bridge.episode(0, 3)
    bridge.tracker.start(1)
    bridge.observe()
    bridge.answer()
    bridge.tracker.end(1, 5, False, {})
    bridge.tracker.start(2)  # before episode 1's final observation: not what the bridge does
    assert bridge.tracker.counts['resyncs'] == 1 and not bridge.tracker.anchored
    assert 'before the final observation' in bridge.tracker.problem
    bridge.observe()
    decision = bridge.tracker.decision()
    assert decision.mode == COLLECT and not decision.record  # keeps the robot going
    bridge.answer()
    rows = len(bridge.tracker.rows)
    bridge.tracker.end(2, 1, False, {})
    bridge.episode(3, 2)  # the start event comes with no observation since the end: anchored
    columns = bridge.take()[0]
    assert len(columns['seq']) == rows + 2
    assert columns['episode'][-2:].tolist() == [3, 3]
    assert columns['seq'].tolist() == list(range(rows + 2))


@pytest.mark.parametrize('trailing', [1, 2])
def test_an_end_event_after_the_next_episodes_first_observations_is_placed(trailing):
    # Episode 0 (3 steps) ends; its end and the next start event arrive only after `trailing`
    # observations of episode 1 were answered.
    bridge = Bridge(tracker())
    bridge.tracker.start(0)
    for _ in range(4 + trailing):
        bridge.observe()
        bridge.answer()
    bridge.tracker.end(0, 3, True, {'success': False, 'return': 0.0})
    bridge.tracker.start(1)
    for step in range(trailing, 4):
        if step:
            bridge.observe()
        if step == 3:
            bridge.tracker.end(1, 3, False, {'success': True, 'return': 1.0})
        bridge.answer()
    columns, obs, _, following = bridge.take()
    assert columns['episode'].tolist() == [0, 0, 0, 1, 1, 1]
    assert obs[:, 0].tolist() == [0, 1, 2, 4, 5, 6]
    assert following[:, 0].tolist() == [1, 2, 3, 5, 6, 7]
    # Up to LAG - 1 trailing observations the terminal flag is still set; later it is lost.
    assert columns['flags'].tolist() == [0, 0, TERMINAL if trailing == 1 else 0,
                                         0, 0, TRUNCATED]
    assert bridge.tracker.counts['late_end_events'] == 1
    assert bridge.tracker.counts['late_end_mislabelled'] == (trailing > 1)
    assert [r['episode'] for r in bridge.tracker.reports] == [0, 1]
    assert bridge.tracker.counts['resyncs'] == 0


def test_an_end_event_later_than_the_late_limit_resyncs():
    bridge = Bridge(tracker())
    bridge.tracker.start(0)
    for _ in range(10):
        bridge.observe()
        bridge.answer()
    bridge.tracker.end(0, 2, False, {})
    assert bridge.tracker.counts['resyncs'] == 1


def push_messages():
    """Return the compiled push contract, the env's observation and (ns) -> [(topic, msg)]."""
    compiled = compile_contract(load_contract(config_file('push', 'contracts')))
    env = make_task('push')
    expected, _ = env.reset(seed=0)
    state = StateMessages(env)

    def messages(ns):
        return [('/' + topic.name, msg) for topic, msg in state.messages(env.robot_state(), ns)]
    return compiled, expected, messages


def test_observations_assemble_per_stamp_and_republished_ones_are_not_new():
    compiled, expected, messages = push_messages()
    assembler = StampedObservations(compiled)
    first, second = messages(100), messages(200)
    # The second step's joint_states arrives before the first step's other topics.
    assert assembler.add(first[0][0], 100, first[0][1]) is None
    assert assembler.add(second[0][0], 200, second[0][1]) is None
    results = [assembler.add(topic, 100, msg) for topic, msg in first[1:]]
    stamp, observation, reason = results[-1]
    assert (stamp, reason) == (100, '')
    assert observation.dtype == np.float32
    np.testing.assert_allclose(observation, expected, rtol=0, atol=1e-6)
    for topic, msg in first:  # the bridge republishing its first observation
        assert assembler.add(topic, 100, msg) is None
    assert assembler.counts['republished'] == 3
    results = [assembler.add(topic, 200, msg) for topic, msg in second[1:]]
    assert results[-1][0] == 200 and results[-1][1] is not None
    assert assembler.add(first[0][0], 100, first[0][1]) is None
    assert assembler.counts['stale'] == 1


def test_observations_with_nan_or_that_do_not_fit_give_no_vector():
    compiled, _, messages = push_messages()
    assembler = StampedObservations(compiled)
    batch = messages(100)
    batch[1][1].pose.position.x = float('nan')
    results = [assembler.add(topic, 100, msg) for topic, msg in batch]
    assert results[-1][1] is None and 'NaN' in results[-1][2]
    batch = messages(200)
    batch[0][1].name = ['shoulder_joint', 'elbow_joint']  # a joint missing
    batch[0][1].position = batch[0][1].position[:2]
    batch[0][1].velocity = batch[0][1].velocity[:2]
    batch[0][1].effort = batch[0][1].effort[:2]
    results = [assembler.add(topic, 200, msg) for topic, msg in batch]
    assert results[-1][:2] == (200, None) and 'wrist_joint' in results[-1][2]
