"""
The learner node's test support: a tiny push-sized setup, the node as a process, a replay stand-in.

The stand-in (plain rclpy, not project code) publishes a demonstration set latched, keeps stream
rows like a replay store and answers /csil/replay/request with the rows after `after`. The
learner node's test modules share the 'learner' domain: they run one after the other in one
pytest process.
"""

from contextlib import contextmanager
import json
from pathlib import Path
import signal
import time

from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.serialization import policy_info
from csil_ros.nodes.messages import (bytes_from_message, bytes_message, DEMONSTRATIONS_TOPIC,
                                     DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, EVALUATION,
                                     json_message, LATCHED_QOS,
                                     LEARNER_STATUS_TOPIC, REPLAY_REQUEST_TOPIC,
                                     REPLAY_STREAM_TOPIC, rows_message, STATUS_QOS,
                                     STREAM_HEADER, STREAM_QOS, transition_row, TRUNCATED,
                                     WEIGHTS_TOPIC)
from diagnostic_msgs.msg import DiagnosticArray
from domains import domain_id
import numpy as np
from ros_clients import NodeProcess, RosClient, status_values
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


@contextmanager
def published_stand_in(tmp_path):
    """Yield a ReplayStandIn with demonstrations published; close it after."""
    path = tmp_path / 'demos.safetensors'
    demonstrations().save(path)
    replay = ReplayStandIn(path)
    try:
        yield replay
    finally:
        replay.close()


def stopped_cleanly(learner, sig=signal.SIGINT, within=10.0):
    """Stop the learner with `sig`; assert it exited 0 within `within` seconds, no traceback."""
    code, seconds, output = learner.stop(sig)
    assert code == 0, f'exit {code} after {signal.Signals(sig).name}:\n{output}'
    assert 'Traceback' not in output, output
    assert seconds < within, f'took {seconds:.1f} s to stop:\n{output}'
    assert learner.process.poll() is not None
