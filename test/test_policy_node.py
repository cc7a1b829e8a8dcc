"""
The policy node as a real process over real DDS, driving a real lockstep bridge.

Robot 0 (root namespace) runs from the start, paced to a learner status that this test plays;
robot 1 (/robot_1) gets its policy node (and its bridge) only late in the run, when weights are
already latched.
The test publishes the weights (fresh push-sized policies) and reads commands, transitions,
episode reports and /diagnostics like the replay node and the experiment runner do.
"""

import json
import time

import bridge_fixtures
from bridge_fixtures import BridgeProcess
from csil_ros.core.config import PolicyConfig
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_to_bytes
from csil_ros.nodes.messages import (bytes_message, EVALUATION, LATCHED_QOS,
                                     LEARNER_STATUS_TOPIC, REPORTS_QOS, rows_from_message,
                                     split_rows, STATUS_QOS, STREAM_QOS, TRANSITIONS_TOPIC,
                                     TRUNCATED, WEIGHTS_TOPIC)
from domains import domain_id
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters, RosClient, status_values, stop_all
from sim_bridge.tasks import make_task
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
import torch

DOMAIN_ID = domain_id('policy_node')
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'OMP_NUM_THREADS': '1'}
OBS_DIM, ACTION_DIM, STEPS = 16, 3, 100  # push: 100 steps per episode
SEED = 4
EVAL_EVERY = 200
# Lockstep robots: a step slowed down by a loaded host is not a stale observation (as in the
# generated experiment files); test_policy_safety.py tests the safe behaviour.
LOCKSTEP_STALE = 'stale_observation_timeout_s:=5.0'


def weights(version, seed=None, nan=False, obs_dim=OBS_DIM, config=PolicyConfig()):
    """Return the bytes of a fresh policy (push-sized by default) with `version`."""
    torch.manual_seed(version if seed is None else seed)
    policy = build_policy(obs_dim, ACTION_DIM, config)
    if nan:
        with torch.no_grad():
            policy.loc_weights[0, 0] = float('nan')
    return policy_to_bytes(policy, version, step=10 * version)


def policy_process(*parameters, namespace=''):
    """Start a policy node for push with -p `parameters`, in `namespace`."""
    arguments = ros_parameters('contract:=push', *parameters)
    if namespace:
        arguments += ['-r', f'__ns:={namespace}']
    return NodeProcess('csil_ros.nodes.policy_node', arguments, ROS_ENV)


class Client(RosClient):
    """This test's rclpy node: publishes weights and learner status, records the rest."""

    def __init__(self):
        """Create the node in its own context on the test domain."""
        super().__init__('policy_test_client', ROS_ENV)
        node = self.node
        self.commands = {'': [], '/robot_1': [], '/robot_2': []}
        self.episodes = {'': [], '/robot_1': [], '/robot_2': []}
        self.rows = []  # transition rows of both robots, in arrival order
        for namespace in self.commands:
            node.create_subscription(
                Float64MultiArray, f'{namespace}/command',
                lambda msg, ns=namespace: self.commands[ns].append(np.array(msg.data)), 100)
            node.create_subscription(
                String, f'{namespace}/policy/episodes',
                lambda msg, ns=namespace: self.episodes[ns].append(json.loads(msg.data)),
                REPORTS_QOS)
        self.rows_subscription = node.create_subscription(
            Float64MultiArray, TRANSITIONS_TOPIC,
            lambda msg: self.rows.extend(rows_from_message(msg, OBS_DIM, ACTION_DIM)),
            STREAM_QOS)
        self.keep_diagnostics()
        self.weights = node.create_publisher(UInt8MultiArray, WEIGHTS_TOPIC, LATCHED_QOS)
        self.status = node.create_publisher(String, LEARNER_STATUS_TOPIC, STATUS_QOS)

    def diagnostic_entry(self, status):
        """Keep a status as (arrival time, {key: value})."""
        return time.monotonic(), status_values(status)

    def policy_status(self, robot, predicate=lambda values: True, timeout=10.0):
        """Wait for a /diagnostics of robot's policy node, from now on, that fits `predicate`."""
        name = f'policy: robot {robot}'
        self.diagnostics.pop(name, None)
        assert self.spin_until(lambda: name in self.diagnostics and predicate(
            self.diagnostics[name][1]), timeout), f'no fitting /diagnostics from {name}'
        return self.diagnostics[name][1]

    def publish_status(self, accept_until):
        """Publish a learner status that lets paced policy nodes collect up to accept_until."""
        self.status.publish(String(data=json.dumps({'phase': 'online',
                                                    'accept_until': accept_until})))

    def robot_rows(self, robot):
        """Return the transition rows of `robot` as (columns, obs, action, next_obs)."""
        rows = [r for r in self.rows if r[0] == robot]
        return split_rows(np.stack(rows) if rows else np.zeros((0, 41)), OBS_DIM, ACTION_DIM)


@pytest.fixture(scope='module')
def run():
    """Start both bridges and robot 0's policy node; stop all with SIGINT, check clean exits."""
    processes = {'bridge_0': BridgeProcess('mode:=lockstep', f'seed:={SEED}', ros_env={
        **bridge_fixtures.ROS_ENV, 'ROS_DOMAIN_ID': str(DOMAIN_ID)})}
    processes['bridge_2'] = NodeProcess(
        'sim_bridge.node',
        ['-r', '__ns:=/robot_2', *ros_parameters('task:=push', 'control_rate_hz:=50.0')], ROS_ENV)
    processes['policy_2'] = policy_process(  # stale only after 5 s: a stall would cut a row
        'robot_id:=2', 'trigger:=timer', 'control_rate_hz:=100.0', LOCKSTEP_STALE,
        namespace='/robot_2')
    processes['policy_0'] = policy_process(
        'robot_id:=0', f'eval_every_steps:={EVAL_EVERY}', 'eval_episodes:=1',
        'pace_to_learner:=true', 'seed:=1', 'diagnostics_period_s:=0.2', LOCKSTEP_STALE)
    client = Client()
    state = {'client': client, 'processes': processes}
    try:
        yield state
    finally:
        client.close()
        codes = stop_all(processes)
        for name, process in processes.items():
            output = process.output()
            assert codes[name] == 0, f'{name} exited with {codes[name]} after SIGINT:\n{output}'
            assert 'Traceback' not in output, output


def test_no_command_before_weights(run):
    client = run['client']
    values = client.policy_status(0, timeout=30.0)
    assert values['weights_version'] == '0'
    client.spin_for(1.0)
    assert client.commands[''] == [] and client.rows == []


def test_episodes_transitions_evaluation_and_pacing(run):
    client = run['client']
    client.weights.publish(bytes_message(weights(1)))
    # The first block (one episode) is evaluated, never paced; collection then waits for a
    # learner status (accept_until counts as 0 until one arrives).
    assert client.spin_until(lambda: client.episodes[''], timeout=20.0), 'no episode report'
    client.spin_for(0.5)
    first = client.episodes[''][0]
    assert first['evaluation'] is True and first['env_steps'] == 0 and first['steps'] == STEPS
    assert first['policy_version'] == 1 and first['robot'] == 0
    columns, _, _, _ = client.robot_rows(0)
    assert len(columns['seq']) == STEPS  # paced: nothing collected yet
    client.publish_status(150)
    values = client.policy_status(0, lambda v: v['waiting_for_learner'] == 'True' and int(
        v['collected_steps']) >= 150, 20.0)  # (a status from before the new limit also waits)
    assert 150 <= int(values['collected_steps']) <= 151  # 151: the final step of an episode
    client.publish_status(10**9)
    assert client.spin_until(lambda: sum(e['evaluation'] for e in client.episodes['']) >= 2,
                             timeout=30.0), 'no second evaluation block'
    columns, obs, action, following = client.robot_rows(0)
    assert columns['seq'].tolist() == list(range(len(columns['seq'])))
    episode, step = columns['episode'], columns['step']
    same = episode[1:] == episode[:-1]
    np.testing.assert_array_equal(following[:-1][same], obs[1:][same])
    assert np.all(step[1:][same] == step[:-1][same] + 1)
    assert np.all(np.abs(action) <= 1.0)
    flags = columns['flags'].astype(int)
    evaluation = (flags & EVALUATION) > 0
    assert evaluation[episode == 0].all() and not evaluation[episode == 1].any()
    assert ((flags & TRUNCATED) > 0).tolist() == (step == STEPS - 1).tolist()
    env = make_task('push')
    np.testing.assert_allclose(obs[0], env.reset(seed=SEED)[0], rtol=0, atol=1e-6)
    reports = client.episodes['']
    blocks = [r['env_steps'] for r in reports if r['evaluation']]
    assert blocks[:2] == [0, EVAL_EVERY]
    assert (~evaluation).sum() >= EVAL_EVERY


def test_new_weights_take_over(run):
    client = run['client']
    seen = len(client.rows)
    client.weights.publish(bytes_message(weights(2)))
    assert client.spin_until(lambda: any(r[0] == 0 and r[4] == 2 for r in client.rows[seen:]),
                             timeout=10.0)
    versions = client.robot_rows(0)[0]['policy_version']
    assert np.all(np.diff(versions) >= 0) and set(versions) == {1.0, 2.0}


def test_bad_weights_are_refused_and_the_node_keeps_acting(run):
    client = run['client']
    bad = [(weights(4)[:-1000], 'unreadable'), (weights(5, nan=True), 'NaN or inf'),
           (weights(7, config=PolicyConfig(hidden_sizes=(32, 32))), 'architecture differs'),
           (weights(8, obs_dim=10), 'the contract has 16'), (weights(1, seed=7), 'not newer')]
    for count, (data, reason) in enumerate(bad, 1):
        client.weights.publish(bytes_message(data))
        values = client.policy_status(0, lambda v, n=count: v['weights_refused'] == str(n))
        assert reason in values['last_weights_refusal']
        assert values['weights_version'] == '2'
    seen = len(client.rows)
    assert client.spin_until(lambda: sum(r[0] == 0 for r in client.rows[seen:]) > 50,
                             timeout=10.0)
    assert {r[4] for r in client.rows[seen:] if r[0] == 0} == {2.0}
    assert 'refused weights (5 so far), keeping version 2' in run['processes'][
        'policy_0'].output()


def test_a_late_policy_node_gets_the_latched_weights_at_once(run):
    client = run['client']
    client.weights.publish(bytes_message(weights(3)))
    client.policy_status(0, lambda v: v['weights_version'] == '3')
    readers = client.rows_subscription.get_publisher_count()
    run['processes']['policy_1'] = policy_process('robot_id:=1', 'swap_at:=episode_end',
                                                  LOCKSTEP_STALE, namespace='/robot_1')
    # Its robot starts once this client reads the new node's rows: a row published before
    # this reader matched the writer would be lost (only the replay's acknowledgements make a
    # policy node resend), and none can come before an observation does.
    assert client.spin_until(
        lambda: client.rows_subscription.get_publisher_count() > readers, 30.0)
    run['processes']['bridge_1'] = NodeProcess(
        'sim_bridge.node',
        ['-r', '__ns:=/robot_1', *ros_parameters('task:=push', 'mode:=lockstep', 'seed:=9')],
        ROS_ENV)
    assert client.spin_until(lambda: client.commands['/robot_1'], timeout=30.0)
    assert client.spin_until(lambda: client.episodes['/robot_1'], timeout=10.0)
    report = client.episodes['/robot_1'][0]
    assert report['robot'] == 1 and report['policy_version'] == 3
    # Rows and reports travel on different topics: the report may come first.
    assert client.spin_until(lambda: len(client.robot_rows(1)[0]['seq']) >= STEPS)
    columns = client.robot_rows(1)[0]
    assert columns['seq'][:STEPS].tolist() == list(range(STEPS))
    assert set(columns['policy_version']) == {3.0}


def test_episode_end_swaps_keep_one_version_per_episode(run):
    client = run['client']
    client.weights.publish(bytes_message(weights(6)))
    assert client.spin_until(lambda: any(e['policy_version'] == 6
                                         for e in client.episodes['/robot_1']), timeout=20.0), \
        client.policy_status(1)
    columns = client.robot_rows(1)[0]
    for episode in set(columns['episode']):
        assert len(set(columns['policy_version'][columns['episode'] == episode])) == 1


def test_a_timer_driven_node_on_a_realtime_robot(run):
    # Robot 2: a realtime bridge at 50 Hz, its policy node ticking at 100 Hz on the newest
    # observation; it joined a running robot, so it records from the first episode start on.
    client = run['client']
    assert client.commands['/robot_2'], 'the timer-driven node sent no command'
    assert client.spin_until(lambda: client.episodes['/robot_2'], timeout=20.0), \
        json.dumps(client.policy_status(2))  # a string: pytest shortens a dict
    assert client.spin_until(lambda: len(client.robot_rows(2)[0]['seq']) >= STEPS // 2)
    columns, obs, _, following = client.robot_rows(2)
    assert columns['seq'].tolist() == list(range(len(columns['seq'])))
    same = columns['episode'][1:] == columns['episode'][:-1]
    np.testing.assert_array_equal(following[:-1][same], obs[1:][same])
    assert np.all(np.diff(columns['step'])[same] >= 1)  # ticks may skip an observation
    # (a window of a loaded host may fall short of the rate: the next one does not)
    values = client.policy_status(2, lambda v: float(v['achieved_rate_hz']) > 10.0)
    assert values['trigger'] == 'timer' and int(values['missed_ticks']) > 0
