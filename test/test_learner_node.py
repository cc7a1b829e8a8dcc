"""
The learner node as a real process over real DDS, with this test in the replay node's role.

The learner runs with small networks and 50 pretraining steps so that a run takes seconds
(`learner_fixtures`); its stops and restarts inside the pretraining phases are in
`test_learner_node_phases.py`.
"""

import signal
import time

from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.learning import Learner
from csil_ros.core.rate_limiter import RateLimiter
from csil_ros.core.serialization import policy_info
from csil_ros.nodes.learner_parameters import (config_fields, FIELD_DOCS, learner_config,
                                               PARAMETERS)
from csil_ros.nodes.learner_stream import EpisodeScores, StreamTracker
from csil_ros.nodes.messages import rows_message, STREAM_QOS, TRANSITIONS_TOPIC
from learner_fixtures import (ACTION_DIM, demonstrations, EPISODE_STEPS, LearnerProcess,
                              MIN_ONLINE, OBS_DIM, published_stand_in, ReplayStandIn, ROS_ENV,
                              stopped_cleanly, stream_rows)
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters
from std_msgs.msg import Float64MultiArray


@pytest.fixture
def stand_in(tmp_path):
    """Yield a replay stand-in with demonstrations published."""
    with published_stand_in(tmp_path) as replay:
        yield replay


def _scalar_tags(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    accumulator = EventAccumulator(str(folder))
    accumulator.Reload()
    return set(accumulator.Tags()['scalars'])


def test_learner_trains_paced_then_resumes_from_its_checkpoint(stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    limiter = RateLimiter(1.0, MIN_ONLINE)
    # The stream began before the learner: 100 rows it never saw, one evaluation episode.
    stand_in.add(stream_rows(1, 100, evaluation_episode=2))
    online_rows = 100 - EPISODE_STEPS
    # A slow status timer: pacing below must work through the status sent on each update.
    learner = LearnerProcess(run_dir, status_period_s=1.0)
    try:
        assert stand_in.spin_until(lambda: stand_in.weights, 60.0), learner.output()
        assert stand_in.weights[0] == 1  # the BC policy, before critic pretraining ends
        assert stand_in.spin_until(lambda: stand_in.requests)
        assert stand_in.requests[0] == 0  # a late learner asks for the whole history
        stand_in.report_episodes(range(8))  # the returns of every episode the test streams
        assert stand_in.spin_until(lambda: stand_in.latest('updates', 0) >= 20
                                   and max(stand_in.weights) > 1), learner.output()
        assert stand_in.spin_until(
            lambda: stand_in.latest('online_transitions') == online_rows
            and stand_in.latest('updates') == limiter.allowed_updates(online_rows))
        assert stand_in.latest('evaluation_transitions') == EPISODE_STEPS
        assert stand_in.latest('phase') == 'finetune'
        assert stand_in.latest('last_replay_seq') == 100
        # Paced: accept_until is the count that allows the next update (tolerance 0).
        assert stand_in.latest('accept_until') == online_rows + 1
        # Live rows with one lost in transit: the learner asks for it and catches up.
        more = stream_rows(101, 60)
        stand_in.add(more[:10])
        stand_in.add(more[10:11], publish=False)
        stand_in.add(more[11:])
        total = online_rows + 60
        assert stand_in.spin_until(lambda: stand_in.latest('online_transitions') == total
                                   and stand_in.latest('updates') == limiter.allowed_updates(
                                       total)), learner.output()
        # It asked for the lost row 111: after = the last replay_seq it held in order, 110, or
        # less where not all of rows 101-110 had been taken when the gap showed (1 run in ~100).
        assert any(100 <= after <= 110 for after in stand_in.requests[1:]), stand_in.requests
        # A paced producer: one transition whenever accept_until lets it (lockstep, tolerance
        # 0); 30 of them within 25 s, where the 1 s status timer alone would take 30 s.
        start, seq = time.monotonic(), 161
        for _ in range(30):
            assert stand_in.spin_until(lambda: stand_in.latest('accept_until') > total), \
                learner.output()
            stand_in.add(stream_rows(seq, 1))
            seq, total = seq + 1, total + 1
        assert time.monotonic() - start < 25.0
        assert stand_in.spin_until(lambda: stand_in.latest('updates') ==
                                   limiter.allowed_updates(total))
        assert all(s['updates'] <= limiter.allowed_updates(s['online_transitions'])
                   for s in stand_in.status)
        assert stand_in.spin_until(lambda: any(
            d.get('updates') == str(stand_in.latest('updates')) for d in stand_in.diagnostics))
        assert stand_in.weights == sorted(stand_in.weights)
        stopped_cleanly(learner, signal.SIGTERM)
    finally:
        learner.stop()
    first_run = {'updates': stand_in.latest('updates'), 'version': max(stand_in.weights)}
    assert (run_dir / 'checkpoint.pt').is_file()
    assert policy_info((run_dir / 'policy.safetensors').read_bytes()).version >= \
        first_run['version']
    scalars = _scalar_tags(run_dir / 'tensorboard')
    assert {'bc/bc_mse', 'critic_pretrain/sq_bellman_error', 'finetune/critic_loss',
            'finetune/reward_mean', 'learner/updates_per_s', 'learner/buffer_size',
            'learner/weights_version', 'online/episode_coherent_reward_mean',
            'online/reward_return_correlation'} <= scalars, scalars

    # Restart: no pretraining, the replay refilled from 0 without counting twice, a higher
    # version, and 20 updates per transition so that it trains when the signal comes.
    stand_in.spin_until(lambda: False, timeout=1.0)  # the stopped learner's last messages
    stand_in.status.clear()
    requests = len(stand_in.requests)
    versions = len(stand_in.weights)
    learner = LearnerProcess(run_dir, updates_per_transition=20.0)
    try:
        assert stand_in.spin_until(lambda: len(stand_in.weights) > versions, 60.0), \
            learner.output()
        assert stand_in.weights[versions] > first_run['version']
        assert stand_in.spin_until(lambda: len(stand_in.requests) > requests)
        assert stand_in.requests[requests] == 0
        assert stand_in.spin_until(lambda: stand_in.latest('updates', 0) >
                                   first_run['updates'] + 20), learner.output()
        assert stand_in.latest('online_transitions') == total
        assert stand_in.latest('phase') == 'finetune'
        assert not {'bc', 'critic_pretrain'} & {s['phase'] for s in stand_in.status}
        stopped_cleanly(learner, signal.SIGINT, within=15.0)
    finally:
        learner.stop()


def test_a_learner_killed_mid_finetune_resumes_above_every_version(stand_in, tmp_path):
    """SIGKILL while updating: the checkpoint is intact, the restart resumes and out-versions."""
    run_dir, rows = tmp_path / 'run', 200
    allowed = RateLimiter(1.0, MIN_ONLINE).allowed_updates(rows)
    stand_in.add(stream_rows(1, rows))
    learner = LearnerProcess(run_dir)
    try:
        assert stand_in.spin_until(lambda: stand_in.latest('updates', 0) >= 120, 60.0), \
            learner.output()
        learner.process.kill()  # SIGKILL: no final checkpoint, no final weights
        assert learner.process.wait(timeout=10.0) == -signal.SIGKILL
    finally:
        learner.stop()
    published = max(stand_in.weights)
    state = load_checkpoint(run_dir / 'checkpoint.pt')  # an atomic write: never torn
    resumed_at = int(state['learner']['counters']['updates'])
    assert 50 <= resumed_at < allowed and state['node']['weights_version'] <= published
    versions = len(stand_in.weights)
    stand_in.status.clear()
    learner = LearnerProcess(run_dir)
    try:
        assert stand_in.spin_until(lambda: len(stand_in.weights) > versions, 60.0), \
            learner.output()
        assert stand_in.weights[versions] > published  # policy nodes never refuse it
        assert stand_in.spin_until(lambda: stand_in.latest('updates') == allowed
                                   and stand_in.latest('online_transitions') == rows), \
            learner.output()
        assert not {'bc', 'critic_pretrain'} & {s['phase'] for s in stand_in.status}
        stopped_cleanly(learner)
    finally:
        learner.stop()


def test_with_the_real_replay_node(tmp_path):
    demonstrations().save(tmp_path / 'demos.safetensors')
    replay = NodeProcess('csil_ros.nodes.replay_node', ros_parameters(
        f'store_dir:={tmp_path / "store"}', f'demonstrations:={tmp_path / "demos.safetensors"}'),
        ROS_ENV)
    robot = ReplayStandIn(None)  # only its status and weights subscriptions, plus:
    transitions = robot.node.create_publisher(Float64MultiArray, TRANSITIONS_TOPIC, STREAM_QOS)
    rows = stream_rows(1, 120)[:, 1:]  # transition rows of robot 0, seq 0..119

    def send(part):
        for row in part:
            transitions.publish(rows_message(row[None], OBS_DIM, ACTION_DIM))

    learner = None
    try:
        assert robot.spin_until(lambda: transitions.get_subscription_count() > 0, 30.0)
        # The writer matched the replay's reader; rows sent before that reader matched the
        # writer would be lost (this stand-in does not resend), so give discovery a moment.
        robot.spin_for(1.0)
        send(rows[:60])  # stored before the learner exists
        learner = LearnerProcess(tmp_path / 'run')
        assert robot.spin_until(lambda: robot.latest('online_transitions') == 60, 60.0), \
            learner.output()
        send(rows[60:])
        assert robot.spin_until(lambda: robot.latest('online_transitions') == 120 and
                                robot.latest('updates') == 120 - MIN_ONLINE + 1), \
            learner.output()
        assert robot.latest('last_replay_seq') == 120 and max(robot.weights) > 1
        stopped_cleanly(learner)
    finally:
        if learner is not None:
            learner.stop()
        robot.close()
        replay_code = replay.stop()
    assert replay_code == 0, replay.output()


def test_pretrained_policy_is_version_1_and_a_wrong_one_exits_1(stand_in, tmp_path):
    values = {name: entry[0] for name, entry in PARAMETERS.items()}
    values.update({'policy.hidden_sizes': [32, 32], 'policy.num_features': 32, 'method': 'bc'})
    policy = tmp_path / 'pretrained.safetensors'
    policy.write_bytes(Learner(OBS_DIM, ACTION_DIM, learner_config(values),
                               demonstrations()).export_policy(7))
    learner = LearnerProcess(tmp_path / 'run', method='bc', pretrained_policy=str(policy))
    try:
        assert stand_in.spin_until(lambda: stand_in.weights and stand_in.latest('phase') ==
                                   'done', 60.0), learner.output()
        stopped_cleanly(learner)
    finally:
        learner.stop()
    published = policy_info((tmp_path / 'run' / 'policy.safetensors').read_bytes())
    assert stand_in.weights == [1] and published.version == 1
    assert published.sha256 == policy_info(policy.read_bytes()).sha256  # no BC step taken
    learner = LearnerProcess(tmp_path / 'other', method='bc', pretrained_policy=str(policy),
                             policy={'hidden_sizes': [32, 32], 'num_features': 64})
    try:
        code = learner.process.wait(timeout=60.0)
    finally:
        learner.stop()
    assert code == 1 and 'architecture' in learner.output(), learner.output()


def test_bad_parameters_exit_1_with_the_reason(tmp_path):
    learner = LearnerProcess(tmp_path / 'run', method='sac')
    try:
        code = learner.process.wait(timeout=30.0)
    finally:
        learner.stop()
    assert code == 1 and 'environment reward' in learner.output(), learner.output()


def test_parameter_table_covers_every_config_field_with_units_and_ranges():
    defaults = {name: entry[0] for name, entry in PARAMETERS.items()}
    config = learner_config(defaults)
    assert config.replay.min_online_transitions == defaults['min_online_transitions']
    assert config.bc.steps == defaults['bc.steps'] and config.policy.hidden_sizes == (256, 256)
    assert set(FIELD_DOCS) == set(config_fields())  # every field described, nothing stale
    for name, (default, text, limits, read_only) in PARAMETERS.items():
        assert text and read_only, name
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            assert limits is not None and limits[0] <= default <= limits[1], name
    tiny = learner_config({**defaults, 'bc.steps': 7, 'policy.hidden_sizes': [8],
                           'device': 'auto'})
    assert tiny.bc.steps == 7 and tiny.policy.hidden_sizes == (8,)
    assert tiny.device in ('cpu', 'cuda')


def test_tracker_keeps_order_drops_duplicates_and_stops_at_gaps():
    limiter, taken = RateLimiter(1.0, 1), []
    tracker = StreamTracker(limiter, taken.append, counted_through=3)  # resumed at seq 3
    rows = stream_rows(1, 10, evaluation_episode=None)
    assert tracker.accept(rows[[1, 0, 2, 2]]) is None  # reordered, duplicated
    assert tracker.last_held == 3 and tracker.duplicates == 1
    assert limiter.inserts == 0  # counted before the restart
    assert tracker.accept(rows[[3, 4, 6, 7]]) == 5  # seq 7 missing: ask after 5
    assert tracker.last_held == 5 and limiter.inserts == 2 and tracker.gaps == 1
    assert tracker.accept(rows[5:]) is None and tracker.last_held == 10
    assert np.concatenate(taken)[:, 0].tolist() == list(range(1, 11))
    assert tracker.snapshot() == {'replay_seq': 10, 'inserts': 7, 'updates': 0}


def test_episode_scores_pair_rewards_with_reported_returns():
    scores = EpisodeScores(OBS_DIM, ACTION_DIM, window=5)
    finished = scores.add_rows(stream_rows(1, 3 * EPISODE_STEPS + 5))
    assert [key for key, _, _ in finished] == [(0, 0), (0, 1), (0, 2)]
    assert finished[0][1].shape == (EPISODE_STEPS, OBS_DIM)
    assert finished[0][2].shape == (EPISODE_STEPS, ACTION_DIM)
    for episode in range(3):
        scores.add_score((0, episode), float(episode))
        scores.add_report({'robot': 0, 'episode': episode, 'return': 2.0 * episode + 1.0})
    assert scores.correlation() == pytest.approx(1.0)
