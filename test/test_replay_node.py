"""
The replay node as a separate process over real DDS, driven by a plain rclpy client.

The client publishes transitions (with a duplicate, a message of another layout, a non-finite
row and a gap), then checks the latched demonstrations, the live stream, answers to replay
requests, the status counts, a restart on the same store and a clean exit on SIGINT/SIGTERM.
"""

import json
from pathlib import Path
import shutil
import signal
import subprocess
import sys

from csil_ros import store
from csil_ros.core.data import DemonstrationSet, transitions_from_episodes
from csil_ros.nodes import messages
from csil_ros.nodes.replay_node import PARAMETERS
from diagnostic_msgs.msg import DiagnosticArray
from domains import domain_id
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters, RosClient, status_values
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / 'sim_bridge' / 'bags' / 'push_demos_mcap'
DOMAIN_ID = domain_id('replay_node')
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
OBS, ACT = 4, 2


class ReplayProcess(NodeProcess):
    """`python -m csil_ros.nodes.replay_node` with -p parameters, output to a temporary file."""

    def __init__(self, *parameters):
        """Start the node process on the test domain."""
        super().__init__('csil_ros.nodes.replay_node', ros_parameters(*parameters), ROS_ENV)

    def stop(self, sig=signal.SIGINT, timeout=15.0):
        """Send `sig` and assert a clean exit 0 (kill after `timeout`); return the output."""
        code = super().stop(sig, timeout)
        output = self.output()
        assert code == 0, f'exit {code} after {signal.Signals(sig).name}:\n{output}'
        assert 'Traceback' not in output, output
        return output


class Client(RosClient):
    """A plain rclpy node in its own context: feeds transitions, records the replay topics."""

    spin_timeout = 15.0

    def __init__(self, obs_dim=OBS, action_dim=ACT):
        """Create the node, its publishers and subscriptions."""
        self.obs_dim, self.action_dim = obs_dim, action_dim
        super().__init__('replay_test_client', ROS_ENV)
        self.stream, self.statuses, self.diagnostics, self.demos = [], [], [], []
        node = self.node
        self.stream_sub = node.create_subscription(
            Float64MultiArray, messages.REPLAY_STREAM_TOPIC, self._on_stream,
            messages.STREAM_QOS)
        node.create_subscription(
            String, messages.REPLAY_STATUS_TOPIC,
            lambda msg: self.statuses.append(json.loads(msg.data)), messages.STATUS_QOS)
        node.create_subscription(
            DiagnosticArray, messages.DIAGNOSTICS_TOPIC,
            lambda msg: self.diagnostics.append(status_values(msg.status[0])),
            messages.DIAGNOSTICS_QOS)
        self.transitions = node.create_publisher(Float64MultiArray, messages.TRANSITIONS_TOPIC,
                                                 messages.STREAM_QOS)
        self.requests = node.create_publisher(String, messages.REPLAY_REQUEST_TOPIC,
                                              messages.STATUS_QOS)

    def _on_stream(self, msg):
        self.stream.append(messages.rows_from_message(msg, self.obs_dim, self.action_dim,
                                                      header=messages.STREAM_HEADER))

    def stream_rows(self, since=0):
        """Return the stream rows of the messages from index `since` on, as one array."""
        width = messages.row_width(self.obs_dim, self.action_dim, messages.STREAM_HEADER)
        return np.concatenate([np.zeros((0, width))] + self.stream[since:])

    def connect(self, timeout=30.0):
        """Wait until the replay node and this client see each other and a status arrived."""
        assert self.spin_until(
            lambda: self.transitions.get_subscription_count() > 0
            and self.requests.get_subscription_count() > 0
            and self.stream_sub.get_publisher_count() > 0 and self.statuses,
            timeout), 'the replay node never showed up'

    def send(self, rows, obs_dim=None):
        """Publish rows as one transition message (of another layout with `obs_dim`)."""
        self.transitions.publish(messages.rows_message(
            np.atleast_2d(rows), obs_dim or self.obs_dim, self.action_dim))

    def request(self, after, learner='test'):
        """Ask for the stored rows after `after`."""
        self.requests.publish(messages.json_message({'learner': learner, 'after': after}))

    def status(self, predicate, timeout=15.0):
        """Return the first status message from now on for which `predicate` holds."""
        since = len(self.statuses)
        assert self.spin_until(
            lambda: any(predicate(s) for s in self.statuses[since:]), timeout), \
            f'no such status; last: {self.statuses[-1:]}'
        return next(s for s in self.statuses[since:] if predicate(s))

    def late_demonstrations(self, timeout=30.0):
        """Subscribe now to the latched demonstrations and return the set that arrives."""
        received = []
        subscription = self.node.create_subscription(
            UInt8MultiArray, messages.DEMONSTRATIONS_TOPIC, received.append,
            messages.LATCHED_QOS)
        assert self.spin_until(lambda: received, timeout), 'no demonstrations arrived'
        self.node.destroy_subscription(subscription)
        return DemonstrationSet.from_bytes(messages.bytes_from_message(received[0]))


def transition(robot, seq, rng, obs_dim=OBS, action_dim=ACT):
    """Return one random transition row of robot `robot` with counter `seq`."""
    return messages.transition_row(robot, seq, 1, seq, 1, 0, rng.normal(size=obs_dim),
                                   rng.uniform(-1, 1, size=action_dim),
                                   rng.normal(size=obs_dim))


def make_demonstrations(path):
    """Write a synthetic 3-episode demonstration set to `path`; return it."""
    rng = np.random.default_rng(0)
    episodes = [{'observations': rng.normal(size=(7, OBS)),
                 'actions': rng.uniform(-1, 1, size=(6, ACT)), 'terminal': i == 0}
                for i in range(3)]
    demos = transitions_from_episodes(episodes, {'source': 'test'})
    demos.save(path)
    return demos


def test_store_layout_is_the_message_layout():
    assert store.TRANSITION_HEADER == messages.TRANSITION_HEADER
    assert store.layout_label(16, 3) == messages.column_label(16, 3)


def test_demonstration_bytes_round_trip(tmp_path):
    demos = make_demonstrations(tmp_path / 'demos.safetensors')
    again = DemonstrationSet.from_bytes(demos.to_bytes())
    assert again.metadata == demos.metadata
    assert np.array_equal(again.observation, demos.observation)
    from_file = DemonstrationSet.from_bytes((tmp_path / 'demos.safetensors').read_bytes())
    assert np.array_equal(from_file.action, demos.action)
    with pytest.raises(ValueError, match='not safetensors'):
        DemonstrationSet.from_bytes(b'\x10' + bytes(20))


def test_stream_requests_status_and_restart(tmp_path):
    demos = make_demonstrations(tmp_path / 'demos.safetensors')
    parameters = (f'store_dir:={tmp_path / "store"}',
                  f'demonstrations:={tmp_path / "demos.safetensors"}', 'demo_episodes:=2',
                  'stream_batch_rows:=3', 'status_period_s:=0.2', 'segment_records:=8')
    rng = np.random.default_rng(1)
    valid = [transition(3, seq, rng) for seq in range(20)]
    valid += [transition(9, 0, rng), transition(9, 3, rng)]  # robot 9 misses seqs 1 and 2
    process, client = ReplayProcess(*parameters), Client()
    try:
        client.connect()
        for row in valid[:10]:
            client.send(row)
        client.send(valid[5])  # a duplicate
        client.send(transition(3, 10, rng, obs_dim=OBS + 1), obs_dim=OBS + 1)  # other layout
        bad = transition(3, 10, rng)
        bad[7] = np.nan
        client.send(bad)
        client.send(np.stack(valid[10:15]))
        for row in valid[15:]:
            client.send(row)
        assert client.spin_until(lambda: len(client.stream_rows()) >= 22)
        live = client.stream_rows()
        assert live[:, 0].tolist() == list(range(1, 23))  # each valid row once, in order
        assert np.array_equal(live[:, 1:], np.stack(valid))

        got = client.late_demonstrations()
        expected = demos.first_episodes(2)
        assert got.num_episodes == 2 and got.metadata['episodes_used'] == 2
        assert np.array_equal(got.observation, expected.observation)
        assert np.array_equal(got.next_action_valid, expected.next_action_valid)

        since = len(client.stream)
        client.request(15)
        client.requests.publish(String(data='{"learner": "x", "after": -1}'))
        assert client.spin_until(lambda: len(client.stream_rows(since)) >= 7)
        client.spin_until(lambda: False, timeout=0.5)  # nothing more may come
        answer = client.stream_rows(since)
        assert answer[:, 0].tolist() == list(range(16, 23))
        assert np.array_equal(answer[:, 1:], np.stack(valid[15:]))
        assert [len(rows) for rows in client.stream[since:]] == [3, 3, 1]

        status = client.status(lambda s: s['bad_requests'] == 1)
        assert (status['stored'], status['last_replay_seq']) == (22, 22)
        assert status['per_robot'] == {'3': 20, '9': 2}
        assert status['per_robot_last_seq'] == {'3': 19, '9': 3}
        assert (status['duplicates'], status['layout_errors'], status['non_finite']) == (1, 1, 1)
        assert (status['gaps'], status['requests'], status['served_rows']) == (2, 1, 7)
        assert status['demonstrations'] == len(expected.observation)
        assert client.spin_until(lambda: any(d.get('stored') == '22'
                                             for d in client.diagnostics))
    finally:
        client.close()
        output = process.stop(signal.SIGINT)
    assert 'dropped a transition message' in output and 'never arrived' in output

    process, client = ReplayProcess(*parameters), Client()
    try:
        client.connect()
        status = client.statuses[-1]
        assert (status['stored'], status['recovery']['records']) == (22, 22)
        assert status['recovery']['truncated_file'] == ''
        client.send(valid[19])  # already stored before the restart
        newer = transition(3, 20, rng)
        client.send(newer)
        assert client.spin_until(lambda: len(client.stream_rows()) >= 1)
        client.request(0)
        assert client.spin_until(lambda: len(client.stream_rows()) >= 24)
        rows = client.stream_rows()
        assert rows[0, 0] == 23 and np.array_equal(rows[0, 1:], newer)
        assert rows[1:, 0].tolist() == list(range(1, 24))
        assert np.array_equal(rows[1:, 1:], np.stack(valid + [newer]))
        status = client.status(lambda s: s['stored'] == 23)
        assert status['duplicates'] == 1 and status['per_robot'] == {'3': 21, '9': 2}
    finally:
        client.close()
        process.stop(signal.SIGTERM)
    names = sorted(p.name for p in (tmp_path / 'store').iterdir())
    assert 'segment-00000000000000000001.seg' in names and 'manifest.json' in names


@pytest.mark.skipif(not BAG.is_dir(), reason='the bundled bag is absent')
def test_bags_imported_through_the_contract(tmp_path):
    bag = tmp_path / 'push_demos_mcap'
    shutil.copytree(BAG, bag)
    process = ReplayProcess(f'store_dir:={tmp_path / "store"}', f"bags:=['{bag}']",
                            'contract:=push', 'demo_episodes:=4')
    client = Client(obs_dim=16, action_dim=3)
    try:
        demos = client.late_demonstrations(timeout=60)
        assert (demos.obs_dim, demos.action_dim, demos.num_episodes) == (16, 3, 4)
        assert demos.metadata['source_bags'] == [str(bag.resolve())]
        client.connect()
        row = transition(0, 0, np.random.default_rng(2), obs_dim=16, action_dim=3)
        client.send(row)
        assert client.spin_until(lambda: len(client.stream_rows()) == 1)
        assert np.array_equal(client.stream_rows()[0, 1:], row)
    finally:
        client.close()
        process.stop(signal.SIGINT)


def test_refuses_to_start_without_what_it_needs(tmp_path):
    with store.TransitionStore(tmp_path / 'other', OBS, ACT):
        pass
    demos = tmp_path / 'demos.safetensors'
    make_demonstrations(demos)
    cases = [
        ((), '`store_dir` is required'),
        ((f'store_dir:={tmp_path / "s1"}',), 'layout (obs_dim, action_dim) is unknown'),
        ((f'store_dir:={tmp_path / "s2"}', f"bags:=['{BAG}']"), 'set `contract`'),
        ((f'store_dir:={tmp_path / "other"}', 'contract:=push'),
         'use another store folder or the matching contract'),
        ((f'store_dir:={tmp_path / "s3"}', f'demonstrations:={demos}', 'contract:=push'),
         'the demonstrations have obs_dim 4'),
        ((f'store_dir:={tmp_path / "s4"}', 'contract:=no_such_contract'), 'no_such_contract'),
    ]
    running = [(ReplayProcess(*parameters), text) for parameters, text in cases]
    for process, text in running:
        try:
            code = process.process.wait(timeout=60)
        finally:
            if process.process.poll() is None:
                process.process.kill()
                process.process.wait(timeout=10)
        output = process.output()
        assert code == 1, output
        assert 'replay: error:' in output and text in output, output
        assert 'Traceback' not in output, output


def test_help_lists_the_parameters():
    result = subprocess.run([sys.executable, '-m', 'csil_ros.nodes.replay_node', '--help'],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    for name in PARAMETERS:
        assert f'  {name} (default' in result.stdout
