"""
Nothing lost when the replay node crashes: a policy node resends what the dead one never stored.

The unit tests drive TransitionOutbox (csil_ros/nodes/outbox.py) with played replay statuses.
The fault-injection test runs a real lockstep bridge, a real policy node and a real replay node
as processes over DDS, kills the replay node with SIGKILL while transitions stream in, restarts
it on the same store, and checks that in the end the store holds every seq of the robot exactly
once, and that a learner reading the store by replay_seq counts each transition once.
"""

import signal

from csil_ros.core.rate_limiter import RateLimiter
from csil_ros.nodes import messages
from csil_ros.nodes.learner_stream import StreamTracker
from csil_ros.nodes.outbox import RESEND_AFTER_STATUSES, TransitionOutbox
from diagnostic_msgs.msg import DiagnosticArray
from domains import domain_id
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters, RosClient, status_values
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
from test_policy_node import weights

DOMAIN_ID = domain_id('replay_crash_recovery')
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'OMP_NUM_THREADS': '1'}
OBS_DIM, ACTION_DIM = 16, 3  # push
COLLECT_STEPS = 1500  # the policy node's max_env_steps: its transitions are seqs 0..1499
KILL_AT = 200  # stored rows when the replay node is killed


class FakePublisher:
    """Records what is published; `readers` is what get_subscription_count() says."""

    def __init__(self):
        """Start with one reader and nothing published."""
        self.readers, self.published = 1, []

    def get_subscription_count(self):
        """Return the number of readers set by the test."""
        return self.readers

    def publish(self, seq):
        """Record the published seq."""
        self.published.append(seq)


def rows(seqs):
    """Return transition-like rows whose seq column is `seqs`."""
    out = np.zeros((len(seqs), 6))
    out[:, 1] = seqs
    return list(out)


def status(instance='a', last=None, missing=None, robot='3'):
    """Return a replay status with robot's last seq and missing ranges."""
    return {'instance': instance, 'per_robot_last_seq': {} if last is None else {robot: last},
            'per_robot_missing': {} if not missing else {robot: missing}}


def outbox(limit=100):
    """Return a TransitionOutbox of robot 3 on a FakePublisher that publishes the seq."""
    publisher = FakePublisher()
    return TransitionOutbox(publisher, lambda row: int(row[1]), limit, robot=3), publisher


def test_acknowledged_rows_are_forgotten_and_missing_ones_kept():
    box, publisher = outbox()
    box.send(rows(range(10)))
    box.acknowledge(status(last=5, missing=[[2, 3]]))  # 2, 3 never stored; 6.. in flight
    assert [int(row[1]) for row, _ in box.sent] == [2, 3, 6, 7, 8, 9]
    box.acknowledge(status(last=9, missing=[[3, 3]], robot='4'))  # another robot's: no ack
    box.acknowledge(status(last=9))
    assert not box.sent and box.counts['acknowledged'] == 10
    assert publisher.published == list(range(10)) and box.counts['resent'] == 0


def test_rows_unacknowledged_through_several_statuses_go_again_in_seq_order():
    box, publisher = outbox()
    box.send(rows(range(6)))
    for _ in range(RESEND_AFTER_STATUSES - 1):
        box.acknowledge(status(last=5, missing=[[1, 2]]))
    publisher.readers = 0  # the new reader not matched yet: held, before the newer rows
    box.send(rows([6, 7]))
    assert publisher.published == list(range(6))
    box.acknowledge(status(last=5, missing=[[1, 2]]))
    assert [int(row[1]) for row in box.held] == [1, 2, 6, 7]
    publisher.readers = 1
    box.send(rows([8]))
    assert publisher.published == list(range(6)) + [1, 2, 6, 7, 8]
    assert box.counts['resent'] == 2
    # Statuses that acknowledge nothing (a replay node that refuses the rows): each resend
    # doubles the wait.
    for _ in range(3 * RESEND_AFTER_STATUSES):
        box.acknowledge(status(last=5, missing=[[1, 2]]))
    resent = publisher.published[11:]
    assert resent == [1, 2, 6, 7, 8] and box.wait == 4 * RESEND_AFTER_STATUSES


def test_a_new_replay_instance_gets_every_unacknowledged_row_at_once():
    box, publisher = outbox()
    box.send(rows(range(8)))
    box.acknowledge(status(last=2))
    box.acknowledge(status(instance='b', last=4, missing=[[1, 1]]))  # the store, reopened
    assert publisher.published == list(range(8)) + [5, 6, 7]
    assert box.counts['replay_restarts'] == 1 and box.counts['acknowledged'] == 5
    box.acknowledge(status(instance='b', last=7))
    assert not box.sent
    diagnostics = box.diagnostics()
    assert diagnostics['resent_transitions'] == 3 and diagnostics['replay_restarts_seen'] == 1


def test_the_holder_is_bounded_and_ignores_an_earlier_run_of_its_robot():
    box, publisher = outbox(limit=3)
    box.send(rows(range(5)))
    assert [int(row[1]) for row, _ in box.sent] == [2, 3, 4]
    assert box.diagnostics()['dropped_unacknowledged_transitions'] == 2
    box.acknowledge(status(last=900))  # the robot id's session before this node started
    assert len(box.sent) == 3 and box.counts['acknowledged'] == 0
    for bad in ({}, {'instance': 'a', 'per_robot_last_seq': []},
                {'instance': 'a', 'per_robot_last_seq': {'3': 1},
                 'per_robot_missing': {'3': [[1]]}}):
        with pytest.raises(ValueError, match='not a replay status'):
            box.acknowledge(bad)


def node_process(module, *parameters):
    """Start `python -m <module> --ros-args -p ...` on this test's domain, output to a file."""
    return NodeProcess(module, ros_parameters(*parameters), ROS_ENV)


class Client(RosClient):
    """This test's rclpy node: latches weights, records replay status, stream and diagnostics."""

    def __init__(self):
        """Create the node in its own context on the test domain."""
        super().__init__('crash_test_client', ROS_ENV)
        node = self.node
        self.statuses, self.stream, self.policy = [], [], {}
        node.create_subscription(
            String, messages.REPLAY_STATUS_TOPIC,
            lambda msg: self.statuses.append(messages.json_from_message(msg)),
            messages.STATUS_QOS)
        node.create_subscription(
            Float64MultiArray, messages.REPLAY_STREAM_TOPIC,
            lambda msg: self.stream.append(messages.rows_from_message(
                msg, OBS_DIM, ACTION_DIM, header=messages.STREAM_HEADER)),
            messages.STREAM_QOS)
        node.create_subscription(DiagnosticArray, messages.DIAGNOSTICS_TOPIC,
                                 self._on_diagnostics, 50)
        self.weights = node.create_publisher(UInt8MultiArray, messages.WEIGHTS_TOPIC,
                                             messages.LATCHED_QOS)
        self.requests = node.create_publisher(String, messages.REPLAY_REQUEST_TOPIC,
                                              messages.STATUS_QOS)

    def _on_diagnostics(self, msg):
        for entry in msg.status:
            if entry.name.startswith('policy'):
                self.policy = status_values(entry)


def test_kill_9_of_the_replay_node_mid_stream_loses_no_transition(tmp_path):
    replay_parameters = (f'store_dir:={tmp_path / "store"}', 'contract:=push',
                         'status_period_s:=0.2')
    processes = {
        'bridge': node_process('sim_bridge.node', 'task:=push', 'mode:=lockstep', 'seed:=3'),
        'policy': node_process('csil_ros.nodes.policy_node', 'contract:=push', 'robot_id:=0',
                               f'max_env_steps:={COLLECT_STEPS}', 'seed:=2',
                               'stale_observation_timeout_s:=5.0', 'diagnostics_period_s:=0.3'),
        'replay': node_process('csil_ros.nodes.replay_node', *replay_parameters)}
    client = Client()
    try:
        client.weights.publish(messages.bytes_message(weights(1)))
        assert client.spin_until(lambda: client.statuses and client.statuses[-1]['stored']
                                 >= KILL_AT, 60.0), processes['policy'].output()
        first, stored_at_kill = client.statuses[-1]['instance'], client.statuses[-1]['stored']
        processes['replay'].process.kill()
        assert processes['replay'].process.wait(timeout=10.0) == -signal.SIGKILL
        assert client.policy.get('done') == 'False'  # killed mid-stream
        # Restarted at once: it takes seconds to come up, and until DDS notices the death the
        # policy node goes on publishing to the dead reader.
        processes['replay'] = node_process('csil_ros.nodes.replay_node', *replay_parameters)

        def settled():
            values, last = client.policy, client.statuses[-1] if client.statuses else {}
            return (values.get('done') == 'True' and values.get('held_transitions') == '0'
                    and values.get('unacknowledged_transitions') == '0'
                    and last.get('instance') not in (None, first)
                    and last['per_robot'].get('0') == int(values['transitions']))
        assert client.spin_until(settled, 60.0), (client.policy, client.statuses[-1:])
        status, values = client.statuses[-1], client.policy
        client.spin_until(lambda: False, 0.5)  # take what is still in flight of the live stream
        client.stream.clear()  # the live stream of both runs: read the store back instead
        client.requests.publish(messages.json_message({'learner': 'test', 'after': 0}))
        assert client.spin_until(lambda: client.stream and len(np.unique(np.concatenate(
            client.stream)[:, 0])) >= status['stored'], 20.0)
    finally:
        client.close()
        codes = {name: process.stop() for name, process in processes.items()}
    for name, process in processes.items():
        assert codes[name] == 0, f'{name} exited with {codes[name]}:\n{process.output()}'
        assert 'Traceback' not in process.output(), process.output()
    transitions = int(values['transitions'])
    assert transitions >= COLLECT_STEPS > stored_at_kill
    stored = np.concatenate(client.stream)
    # A live row that was still in flight at the clear repeats the answer's row of its
    # replay_seq; a duplicate in the store would have a replay_seq of its own (caught below).
    stored = stored[np.unique(stored[:, 0], return_index=True)[1]]
    assert stored[:, 0].tolist() == list(range(1, transitions + 1))  # replay_seq, no hole
    seqs = stored[:, 2].astype(int)
    assert sorted(seqs.tolist()) == list(range(transitions))  # every seq once
    assert status['gaps'] == 0 and status['per_robot_missing'] == {}
    assert int(values['replay_restarts_seen']) == 1 and int(values['resent_transitions']) > 0
    assert int(values['dropped_unacknowledged_transitions']) == 0
    counted = []  # the learner's side: rows in replay_seq order, each transition counted once
    tracker = StreamTracker(RateLimiter(1.0, 1), counted.append)
    assert tracker.accept(stored) is None and tracker.rows == transitions
    assert tracker.limiter.inserts == transitions and tracker.duplicates == 0
    late = int(np.sum(seqs[1:] < np.maximum.accumulate(seqs)[:-1]))
    print(f'{transitions} transitions, replay killed at {stored_at_kill} stored; after the '
          f'restart: {values["resent_transitions"]} resent, {status["filled"]} stored into '
          f'gaps ({late} after a higher seq), {status["duplicates"]} duplicates dropped')
