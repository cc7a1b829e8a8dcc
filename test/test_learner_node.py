"""
The learner node as a real process over real DDS, with this test in the replay node's role.

The stand-in (plain rclpy) publishes a tiny push-sized demonstration set latched, keeps stream
rows like a replay store and answers /csil/replay/request with the rows after `after`. The
learner runs with small networks and 50 pretraining steps so that a run takes seconds.
"""

import json
from pathlib import Path
import signal
import time

from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.learning import Learner
from csil_ros.core.rate_limiter import RateLimiter
from csil_ros.core.serialization import policy_info
from csil_ros.nodes.learner_parameters import (config_fields, FIELD_DOCS, learner_config,
                                               PARAMETERS)
from csil_ros.nodes.learner_stream import EpisodeScores, StreamTracker
from csil_ros.nodes.messages import (bytes_from_message, bytes_message, DEMONSTRATIONS_TOPIC,
                                     DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, EVALUATION,
                                     json_message, LATCHED_QOS,
                                     LEARNER_STATUS_TOPIC, REPLAY_REQUEST_TOPIC,
                                     REPLAY_STREAM_TOPIC, rows_message, STATUS_QOS,
                                     STREAM_HEADER, STREAM_QOS, transition_row,
                                     TRANSITIONS_TOPIC, TRUNCATED,
                                     WEIGHTS_TOPIC)
from diagnostic_msgs.msg import DiagnosticArray
from domains import domain_id
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters, RosClient, status_values
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
import yaml

DOMAIN_ID = domain_id('learner')
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'OMP_NUM_THREADS': '1'}
OBS_DIM, ACTION_DIM = 16, 3
MIN_ONLINE = 40
EPISODE_STEPS = 20
# The nested params file form: `bc: {steps: 50}` is the parameter bc.steps.
TINY = {'policy': {'hidden_sizes': [32, 32], 'num_features': 32},
        'critic': {'hidden_size': 32},
        'bc': {'steps': 50, 'batch_size': 32},
        'critic_pretrain': {'steps': 50, 'batch_size': 32},
        'replay': {'online_batch_size': 32, 'demo_batch_size': 32},
        'min_online_transitions': MIN_ONLINE, 'insert_tolerance': 0,
        'publish_every_updates': 20, 'publish_every_s': 0.0, 'checkpoint_every_updates': 50,
        'metrics_every_updates': 10, 'status_period_s': 0.1, 'resync_period_s': 0.5,
        'torch_threads': 1}


def demonstrations():
    """Return a small random push-sized demonstration set."""
    rng = np.random.default_rng(0)
    return transitions_from_episodes([
        {'observations': rng.normal(size=(31, OBS_DIM)),
         'actions': np.tanh(rng.normal(size=(30, ACTION_DIM))), 'terminal': False}
        for _ in range(4)])


def stream_rows(first_seq, count, evaluation_episode=None):
    """Return `count` stream rows from replay_seq `first_seq`, episodes of EPISODE_STEPS."""
    rng = np.random.default_rng(first_seq)
    rows = []
    for seq in range(first_seq, first_seq + count):
        episode, step = divmod(seq - 1, EPISODE_STEPS)
        flags = TRUNCATED if step == EPISODE_STEPS - 1 else 0
        if episode == evaluation_episode:
            flags |= EVALUATION
        row = transition_row(0, seq - 1, episode, step, 1, flags, rng.normal(size=OBS_DIM),
                             np.tanh(rng.normal(size=ACTION_DIM)), rng.normal(size=OBS_DIM))
        rows.append(np.concatenate(([seq], row)))
    return np.stack(rows)


class LearnerProcess(NodeProcess):
    """`python -m csil_ros.nodes.learner_node` with a params file, output to a temporary file."""

    def __init__(self, run_dir, **overrides):
        """Write the params file and start the node on the test domain."""
        values = {**TINY, 'run_dir': str(run_dir), **overrides}
        self.params = Path(run_dir).with_suffix('.params.yaml')
        self.params.write_text(yaml.safe_dump({'learner': {'ros__parameters': values}}))
        super().__init__('csil_ros.nodes.learner_node', ['--params-file', str(self.params)],
                         ROS_ENV)

    def stop(self, sig=signal.SIGINT, timeout=15.0):
        """Send `sig`, wait for the exit (kill after `timeout`); return (code, seconds, output)."""
        start = time.monotonic()
        code = super().stop(sig, timeout)
        return code, time.monotonic() - start, self.output()


class ReplayStandIn(RosClient):
    """
    A plain rclpy node playing the replay node: demonstrations, stream, request answers.

    Without a demonstration file it only listens (status, weights, diagnostics), beside the
    real replay node.
    """

    spin_timeout = 20.0

    def __init__(self, demos_path):
        """Publish the demonstrations latched, answer requests; record what the learner says."""
        super().__init__('replay_stand_in', ROS_ENV)
        self.store = np.zeros((0, len(STREAM_HEADER) + 2 * OBS_DIM + ACTION_DIM))
        self.weights, self.status, self.requests, self.diagnostics = [], [], [], []
        node = self.node
        if demos_path is not None:
            self.demos = node.create_publisher(UInt8MultiArray, DEMONSTRATIONS_TOPIC,
                                               LATCHED_QOS)
            self.demos.publish(bytes_message(Path(demos_path).read_bytes()))
        self.stream = node.create_publisher(Float64MultiArray, REPLAY_STREAM_TOPIC, STREAM_QOS)
        node.create_subscription(UInt8MultiArray, WEIGHTS_TOPIC, lambda msg: self.weights.append(
            policy_info(bytes_from_message(msg)).version), LATCHED_QOS)
        node.create_subscription(String, LEARNER_STATUS_TOPIC, lambda msg: self.status.append(
            json.loads(msg.data)), STATUS_QOS)
        if demos_path is not None:  # else the real replay node answers
            node.create_subscription(String, REPLAY_REQUEST_TOPIC, self._on_request, STATUS_QOS)
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, lambda msg: [
            self.diagnostics.append(status_values(status))
            for status in msg.status if status.name.startswith('learner')], DIAGNOSTICS_QOS)
        self.episodes = node.create_publisher(String, 'policy/episodes', STATUS_QOS)

    def report_episodes(self, episodes):
        """Publish policy/episodes reports (once the learner subscribes) with some returns."""
        assert self.spin_until(lambda: self.episodes.get_subscription_count() > 0)
        for episode in episodes:
            self.episodes.publish(json_message({
                'robot': 0, 'episode': episode, 'evaluation': False, 'success': False,
                'return': float(episode % 3), 'steps': EPISODE_STEPS, 'policy_version': 1,
                'env_steps': EPISODE_STEPS * (episode + 1)}))

    def _on_request(self, msg):
        after = json.loads(msg.data)['after']
        self.requests.append(after)
        self._send(self.store[self.store[:, 0] > after])

    def _send(self, rows):
        for start in range(0, len(rows), 1024):
            self.stream.publish(rows_message(rows[start:start + 1024], OBS_DIM, ACTION_DIM,
                                             STREAM_HEADER))

    def add(self, rows, publish=True):
        """Store rows; publish them live (a dropped one is sent only when asked for)."""
        self.store = np.concatenate((self.store, rows))
        if publish:
            self._send(rows)

    def latest(self, key, default=None):
        """Return the newest status value of `key`."""
        return self.status[-1][key] if self.status else default


@pytest.fixture
def stand_in(tmp_path):
    """Yield a ReplayStandIn with demonstrations published."""
    path = tmp_path / 'demos.safetensors'
    demonstrations().save(path)
    replay = ReplayStandIn(path)
    yield replay
    replay.close()


def _stopped_cleanly(learner, sig=signal.SIGINT, within=10.0):
    code, seconds, output = learner.stop(sig)
    assert code == 0, f'exit {code} after {signal.Signals(sig).name}:\n{output}'
    assert 'Traceback' not in output, output
    assert seconds < within, f'took {seconds:.1f} s to stop:\n{output}'
    assert learner.process.poll() is not None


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
        _stopped_cleanly(learner, signal.SIGTERM)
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
        _stopped_cleanly(learner, signal.SIGINT, within=15.0)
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
        _stopped_cleanly(learner)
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
        _stopped_cleanly(learner)
    finally:
        if learner is not None:
            learner.stop()
        robot.close()
        replay_code = replay.stop()
    assert replay_code == 0, replay.output()


def _sigint_in_phase(stand_in, run_dir, phase):
    """Start a learner whose `phase` (bc or critic_pretrain) never ends; SIGINT it there."""
    learner = LearnerProcess(run_dir, **{phase: {'steps': 10**7, 'batch_size': 32}})
    try:
        assert stand_in.spin_until(lambda: stand_in.latest('phase') == phase, 60.0), \
            learner.output()
        _stopped_cleanly(learner, signal.SIGINT, within=15.0)
    finally:
        learner.stop()


def _restart_until_updates(stand_in, run_dir, rows, **overrides):
    """Restart the learner on run_dir with the default phases, feed rows, stop after them."""
    allowed = RateLimiter(1.0, MIN_ONLINE).allowed_updates(rows)
    stand_in.add(stream_rows(1, rows))
    stand_in.status.clear()
    learner = LearnerProcess(run_dir, **overrides)
    try:
        assert stand_in.spin_until(lambda: stand_in.latest('updates') == allowed, 60.0), \
            learner.output()
        phases = {s['phase'] for s in stand_in.status}
        _stopped_cleanly(learner)
    finally:
        learner.stop()
    return learner.output(), phases, allowed


def test_sigint_during_bc_keeps_its_steps_and_the_restart_continues_bc(stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    _sigint_in_phase(stand_in, run_dir, 'bc')
    assert not stand_in.weights  # nothing published from an unfinished BC
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'bc' and state['node']['weights_version'] == 0
    done = state['learner']['phase']['done']
    assert state['learner']['phase']['name'] == 'bc' and done > 0
    assert state['learner']['counters']['bc_steps'] == 0  # counted when the phase ends
    # The restart asks for 50 BC steps: a phase that has taken more ends at once with them.
    output, phases, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30)
    assert f'resumed in BC at step {done} of 10000000' in output and 'BC continues' in output
    assert min(stand_in.weights) == 1  # BC's policy is still version 1
    counters = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (max(50, done), 50)
    assert counters['updates'] == allowed


def test_sigint_during_critic_pretraining_keeps_bc_and_the_restart_continues_it(
        stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    _sigint_in_phase(stand_in, run_dir, 'critic_pretrain')
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'critic_pretrain'
    assert state['learner']['counters']['bc_steps'] == 50
    done = state['learner']['phase']['done']
    assert state['learner']['phase']['name'] == 'critic_pretrain' and done > 0
    output, phases, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30)
    assert 'bc' not in phases
    assert f'BC kept, critic pretraining continues at step {done} of 10000000' in output
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'online' and 'phase' not in state['learner']
    counters = state['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (50, max(50, done))
    assert counters['updates'] == allowed


def test_kill_9_during_critic_pretraining_keeps_bc_and_the_restart_redoes_that_phase(
        stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    learner = LearnerProcess(run_dir, critic_pretrain={'steps': 10**7, 'batch_size': 32})
    try:
        assert stand_in.spin_until(lambda: stand_in.latest('phase') == 'critic_pretrain',
                                   60.0), learner.output()
        learner.process.kill()  # SIGKILL: only the checkpoint written before the phase
        assert learner.process.wait(timeout=10.0) == -signal.SIGKILL
    finally:
        learner.stop()
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    assert state['node']['next_phase'] == 'critic_pretrain' and 'phase' not in state['learner']
    assert state['learner']['counters']['bc_steps'] == 50
    output, phases, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30)
    assert 'bc' not in phases and 'BC kept, critic pretraining restarts' in output
    counters = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (50, 50)
    assert counters['updates'] == allowed


def test_a_restart_in_bc_with_a_pretrained_policy_uses_it_and_pretrains_the_critic(
        stand_in, tmp_path):
    run_dir = tmp_path / 'run'
    _sigint_in_phase(stand_in, run_dir, 'bc')
    done = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['phase']['done']
    values = {name: entry[0] for name, entry in PARAMETERS.items()}
    values.update({'policy.hidden_sizes': [32, 32], 'policy.num_features': 32})
    policy = tmp_path / 'pretrained.safetensors'
    policy.write_bytes(Learner(OBS_DIM, ACTION_DIM, learner_config(values),
                               demonstrations()).export_policy(7))
    output, _, allowed = _restart_until_updates(stand_in, run_dir, MIN_ONLINE + 30,
                                                pretrained_policy=str(policy))
    assert f"instead of the checkpoint's BC ({done} of 10000000 steps, dropped)" in output
    assert min(stand_in.weights) == 1  # the given policy, published once it replaced BC
    counters = load_checkpoint(run_dir / 'checkpoint.pt')['learner']['counters']
    assert (counters['bc_steps'], counters['critic_pretrain_steps']) == (0, 50)
    assert counters['updates'] == allowed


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
        _stopped_cleanly(learner)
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
