"""
The policy node's safe behaviour, injected over real DDS: bad and stale observations, weights.

Three real policy nodes, each in its own namespace: 'hold' (observation trigger, rate-limited),
'fixed' (timer trigger, a safe command that is not zero) and 'silent' (observation trigger).
This test plays the robots with a plain rclpy client (as csil_ros/bench/latency.py's
RobotStandIn does): it publishes the push contract's observation topics with one stamp per step,
injects NaN, inf, a joint state of the wrong size and silences, and checks every command the
nodes send, byte for byte, and their /diagnostics counts. The ROS-free parts (CommandGuard, the
bookkeeping's interrupt) are tested directly at the end.
"""

import json
import math
import time

from csil_ros.core.config import PolicyConfig
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_to_bytes
from csil_ros.core.spaces import ActionBounds
from csil_ros.nodes.episodes import EpisodeTracker, EvaluationSchedule, LAG
from csil_ros.nodes.messages import bytes_message, LATCHED_QOS, MAX_JSON_CHARS, WEIGHTS_TOPIC
from csil_ros.nodes.outbox import Outbox
from csil_ros.nodes.safety import CommandGuard
from diagnostic_msgs.msg import DiagnosticStatus
from domains import domain_id
from geometry_msgs.msg import PointStamped, PoseStamped
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters, RosClient, status_values, stop_all
from security_fixtures import pickle_payload
from sensor_msgs.msg import JointState
from sim_bridge.messages import QOS, stamp
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
import torch

DOMAIN_ID = domain_id('policy_safety')
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'OMP_NUM_THREADS': '1'}
JOINTS = ['shoulder_joint', 'elbow_joint', 'wrist_joint']
LABEL = ','.join(JOINTS)
SAFE = [0.5, -0.25, 0.0]  # rad/s: the 'fixed' node's safe command
STALE_S = 1.5  # s: well above a stall of this process under load (CI), so spells are ours
MAX_CHANGE = 0.25  # rad/s per command: the 'hold' node's rate limit
NODES = {  # namespace -> (robot_id, parameters)
    '/hold': (10, ['safe_behaviour:=hold', f'max_command_change:={MAX_CHANGE}']),
    '/fixed': (11, ['safe_behaviour:=fixed', f'safe_command:={SAFE}', 'trigger:=timer',
                    'control_rate_hz:=50.0']),
    '/silent': (12, ['safe_behaviour:=silent']),
}


def weights(version, value=None):
    """Return push-sized policy bytes; `value` overwrites one weight (NaN, inf)."""
    torch.manual_seed(version)
    policy = build_policy(16, 3, PolicyConfig())
    if value is not None:
        with torch.no_grad():
            policy.loc_weights[0, 0] = value
    return policy_to_bytes(policy, version, step=version)


def start_policy(namespace, robot, parameters):
    """Start a policy node process in `namespace`."""
    arguments = ['-p', 'contract:=push', '-p', f'robot_id:={robot}',
                 '-p', f'stale_observation_timeout_s:={STALE_S}',
                 '-p', 'diagnostics_period_s:=0.2', '-r', f'__ns:={namespace}',
                 *ros_parameters(*parameters)]
    return NodeProcess('csil_ros.nodes.policy_node', arguments, ROS_ENV)


class Robots(RosClient):
    """Plays one robot per namespace: observations and events out; commands, diagnostics in."""

    def __init__(self, namespaces):
        """Create the client node in its own context on this module's domain."""
        super().__init__('safety_robots', ROS_ENV)
        node = self.node
        self.publishers, self.commands = {}, {}
        self.last = {}  # namespace -> the messages of its latest observation
        self.stamp = time.time_ns()
        for ns in namespaces:
            self.publishers[ns] = {
                'joints': node.create_publisher(JointState, f'{ns}/joint_states', QOS),
                'puck': node.create_publisher(PoseStamped, f'{ns}/puck_pose', QOS),
                'goal': node.create_publisher(PointStamped, f'{ns}/goal_point', QOS),
                'event': node.create_publisher(String, f'{ns}/episode_event', QOS)}
            self.commands[ns] = []  # (bytes of the data, layout label) in arrival order
            node.create_subscription(
                Float64MultiArray, f'{ns}/command',
                lambda msg, ns=ns: self.commands[ns].append(
                    (bytes(msg.data), msg.layout.dim[0].label if msg.layout.dim else '')), QOS)
        self.keep_diagnostics()
        self.weights = node.create_publisher(UInt8MultiArray, WEIGHTS_TOPIC, LATCHED_QOS)
        self.rng = np.random.default_rng(0)

    def diagnostic_entry(self, status):
        """Keep a status as (arrival time, level, {key: value})."""
        return time.monotonic(), status.level, status_values(status)

    def observe(self, ns, position=None, puck_x=0.38, joints=3):
        """Publish one step's observation topics with a new stamp (random joint values)."""
        self.stamp += 50_000_000
        position = self.rng.uniform(-1, 1, joints).tolist() if position is None else position
        msgs = (JointState(name=JOINTS, position=position,
                           velocity=self.rng.uniform(-1, 1, 3).tolist(), effort=[0.0] * 3),
                PoseStamped(), PointStamped())
        msgs[1].pose.position.x, msgs[1].pose.orientation.w = puck_x, 1.0
        msgs[2].point.x, msgs[2].point.y = 0.45, 0.05
        for msg in msgs:
            msg.header.stamp = stamp(self.stamp)
        self.last[ns] = msgs
        self.republish(ns)

    def republish(self, ns):
        """Publish the latest observation of `ns` again, same stamp (as a lockstep bridge does)."""
        for msg, key in zip(self.last[ns], ('joints', 'puck', 'goal')):
            self.publishers[ns][key].publish(msg)

    def start_episode(self, ns, number=0):
        """Publish an episode start event."""
        self.publishers[ns]['event'].publish(
            String(data=json.dumps({'event': 'start', 'episode': number})))

    def wake(self, ns):
        """End a stale spell of the idle time before a test: one observation, its answers."""
        self.observe(ns)
        self.spin_for(0.2)

    def answers(self, ns, seconds=0.2, **observation):
        """Publish an observation; return the commands that arrive within `seconds`."""
        seen = len(self.commands[ns])
        self.observe(ns, **observation)
        self.spin_for(seconds)
        return self.commands[ns][seen:]

    def answer(self, ns, **observation):
        """Publish an observation; return the one command that answers it."""
        seen = len(self.commands[ns])
        self.observe(ns, **observation)
        assert self.spin_until(lambda: len(self.commands[ns]) > seen, 5.0), f'{ns}: no answer'
        self.spin_for(0.1)  # and nothing else
        assert len(self.commands[ns]) == seen + 1, self.commands[ns][seen:]
        return self.commands[ns][-1]

    def status(self, ns, predicate=lambda level, values: True, timeout=5.0):
        """Wait for a fresh /diagnostics of the node in `ns` fitting predicate(level, values)."""
        name = f'policy: robot {NODES[ns][0]}'
        self.diagnostics.pop(name, None)
        assert self.spin_until(lambda: name in self.diagnostics and predicate(
            *self.diagnostics[name][1:]), timeout), (name, self.diagnostics.get(name))
        return self.diagnostics[name][1:]


def values_of(command):
    """Return a received command's values."""
    return np.frombuffer(command[0], dtype=np.float64)


@pytest.fixture(scope='module')
def robots():
    """Start the three policy nodes with version 1 latched; stop them with SIGINT at the end."""
    processes = {ns: start_policy(ns, robot, parameters)
                 for ns, (robot, parameters) in NODES.items()}
    client = Robots(NODES)
    try:
        client.weights.publish(bytes_message(weights(1)))
        deadline = time.monotonic() + 60.0
        for ns in NODES:  # each node acts once it has the weights and an observation
            client.start_episode(ns)
            client.observe(ns)
            # An observation-triggered node gets the first observation again until it answers:
            # a newer one before the weights were parsed would leave the episode's first
            # observation unanswered, and the episode unrecorded. A timer node acts on no
            # observation older than STALE_S, so it gets new ones.
            timer = 'trigger:=timer' in NODES[ns][1]
            while not client.commands[ns]:
                assert time.monotonic() < deadline, f'{ns} never commanded'
                assert processes[ns].process.poll() is None, ns
                client.spin_for(0.2)
                if timer:
                    client.observe(ns)
                else:
                    client.republish(ns)
        client.spin_for(0.2)
        yield client
    finally:
        client.close()
        codes = stop_all(processes)
        for ns, process in processes.items():
            output = process.output()
            assert codes[ns] == 0 and 'Traceback' not in output, \
                f'{ns} exited {codes[ns]}:\n{output}'


BAD = [{'position': [math.nan, 0.0, 0.0]}, {'puck_x': math.inf},
       {'joints': 2}]  # NaN, inf, a joint state of the wrong size


def test_hold_answers_bad_observations_with_the_last_command_byte_for_byte(robots):
    ns = '/hold'
    _, before = robots.status(ns)
    robots.wake(ns)
    for bad in BAD:
        last = robots.answer(ns)  # a command computed by the policy
        assert robots.answer(ns, **bad) == last  # the same bytes and label again
        assert last[1] == LABEL
    computed = robots.answer(ns)
    if computed == last:  # a stall past STALE_S made it the hold that ends a stale spell
        computed = robots.answer(ns)
    assert computed != last
    level, values = robots.status(
        ns, lambda level, v: int(v['refused_observations']) >= int(
            before['refused_observations']) + 3)
    delta = {key: int(values[key]) - int(before[key])
             for key in ('safe_commands', 'stale_spells')}
    # Idle time before the test may have made a stale spell, and its end gets a hold too; a
    # stall of the test process (CI under load) makes more, whose end may be a bad one's hold.
    spells = delta['stale_spells'] + (before['stale'] == 'True')
    assert 3 + spells - delta['stale_spells'] <= delta['safe_commands'] <= 3 + spells
    assert values['safe_behaviour'] == 'hold'
    # A cut transition is dropped (counted) once LAG newer observations show where it ends; a
    # stall of the test process past STALE_S (CI under load) turns an answer into a hold, and
    # a transition then ends later: LAG more observations settle the first two cuts in any case.
    for _ in range(LAG):
        robots.answer(ns)
    level, values = robots.status(ns, lambda level, v: int(v['interrupted_transitions']) >= 2)


def test_hold_is_rate_limited_and_a_stale_spell_gets_the_hold_after_it(robots):
    ns = '/hold'
    robots.wake(ns)
    commands = [values_of(robots.answer(ns)) for _ in range(12)]
    assert np.all(np.abs(np.diff(commands, axis=0)) <= MAX_CHANGE + 1e-12)
    last = robots.commands[ns][-1]
    # The robot goes silent after the node's answer.
    level, values = robots.status(ns, lambda level, v: v['stale'] == 'True', STALE_S + 5.0)
    assert level == DiagnosticStatus.ERROR and int(values['stale_spells']) >= 1
    assert robots.commands[ns][-1] is last  # the observation trigger never sends on its own
    assert robots.answer(ns) == last  # the first observation after the spell: hold
    assert robots.answer(ns) != last  # then the policy again
    level, values = robots.status(ns, lambda level, v: v['stale'] == 'False')
    assert int(values['rate_limited_commands']) > 0


def test_silent_sends_nothing_for_a_bad_observation_or_after_a_stale_spell(robots):
    ns = '/silent'
    robots.wake(ns)
    for bad in BAD:
        robots.answer(ns)
        assert robots.answers(ns, **bad) == []
    robots.answer(ns)
    level, values = robots.status(ns, lambda level, v: v['stale'] == 'True', STALE_S + 5.0)
    assert level == DiagnosticStatus.ERROR
    assert robots.answers(ns) == []
    robots.answer(ns)
    level, values = robots.status(ns, lambda level, v: v['stale'] == 'False')
    assert values['safe_commands'] == '0' and values['refused_observations'] == '3'
    assert int(values['stale_spells']) >= 1  # (the idle time before the test may add one)


def test_fixed_in_the_timer_trigger_sends_the_safe_command_byte_for_byte(robots):
    ns, safe = '/fixed', (np.array(SAFE).tobytes(), LABEL)
    _, before = robots.status(ns)
    robots.wake(ns)
    for bad in BAD:
        assert robots.answer(ns) != safe  # computed at the next tick, then the node waits
        assert robots.answer(ns, **bad) == safe
    assert robots.answer(ns) != safe
    seen = len(robots.commands[ns])
    robots.spin_until(lambda: robots.diagnostics.get('policy: robot 11', (0, 0, {}))[2].get(
        'stale') == 'True', STALE_S + 5.0)
    level, values = robots.status(ns, lambda level, v: v['stale'] == 'True')
    assert level == DiagnosticStatus.ERROR
    robots.spin_for(0.3)
    spell = robots.commands[ns][seen:]
    assert len(spell) >= 10 and set(spell) == {safe}  # one at every 50 Hz tick
    # On a slow host the spell's last tick can cross the observation: such stragglers are the
    # safe command, and the observation's own answer follows them.
    seen = len(robots.commands[ns])
    robots.observe(ns)
    assert robots.spin_until(lambda: safe not in robots.commands[ns][-1:], 5.0)
    after = robots.commands[ns][seen:]
    assert after[-1] != safe and set(after[:-1]) <= {safe}, after
    level, values = robots.status(ns, lambda level, v: v['stale'] == 'False')
    assert int(values['stale_ticks']) - int(before['stale_ticks']) >= len(spell)
    assert int(values['stale_spells']) > int(before['stale_spells'])
    assert int(values['refused_observations']) == 3


def test_pickle_inf_and_nan_weights_are_refused_and_the_policy_stays(robots, tmp_path):
    marker = tmp_path / 'unpickled'
    bad = [(pickle_payload(marker), 'is a Python pickle, not safetensors'),
           (weights(2, math.inf), 'NaN or inf'), (weights(3, math.nan), 'NaN or inf')]
    for count, (data, reason) in enumerate(bad, 1):
        robots.weights.publish(bytes_message(data))
        for ns in NODES:
            level, values = robots.status(ns, lambda level, v, n=count: v['weights_refused']
                                          == str(n))
            assert reason in values['last_weights_refusal'], values['last_weights_refusal']
            assert values['weights_version'] == '1'
    assert robots.answer('/hold')[1] == LABEL
    assert not marker.exists()


def test_an_oversized_episode_event_is_refused_before_parsing(robots):
    ns = '/hold'
    _, before = robots.status(ns)
    huge = json.dumps({'event': 'start', 'episode': 0, 'pad': 'x' * MAX_JSON_CHARS})
    robots.publishers[ns]['event'].publish(String(data=huge))
    robots.status(ns, lambda level, v: int(v['refused_events']) == int(
        before['refused_events']) + 1)
    robots.wake(ns)
    robots.answer(ns)


def test_a_safe_command_outside_the_bounds_stops_the_node_at_start(tmp_path):
    process = start_policy('/bad', 13, ['safe_behaviour:=fixed', 'safe_command:=[9.0, 0.0, 0.0]'])
    assert process.wait(timeout=60.0) == 1
    assert 'safe_command [9.0, 0.0, 0.0] is not within the bounds' in process.output()


BOUNDS = ActionBounds((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))


def test_guard_clamps_rate_limits_records_what_was_sent_and_falls_back():
    guard = CommandGuard(BOUNDS, 'hold', [0.0], 0.5)
    assert guard.fallback() is None  # hold: nothing before the first command
    physical, executed = guard.command([1.5, 0.0, -0.25])
    assert physical.tolist() == [2.0, 0.0, -0.5] and executed.tolist() == [1.0, 0.0, -0.25]
    physical, executed = guard.command([-1.0, 0.1, -0.25])  # 2.0 -> -2.0 limited to 1.5
    np.testing.assert_allclose(physical, [1.5, 0.2, -0.5], rtol=0, atol=1e-7)
    np.testing.assert_allclose(executed, [0.75, 0.1, -0.25], rtol=0, atol=1e-7)
    assert guard.command([math.nan, 0.0, 0.0]) == (None, None)
    assert guard.fallback().tobytes() == physical.tobytes()  # hold: exactly what was sent
    assert dict(guard.counts) == {'clamped': 1, 'rate_limited': 1, 'non_finite_actions': 1,
                                  'safe_commands': 1}
    fixed = CommandGuard(BOUNDS, 'fixed', [0.5, -0.5, 0.0], 0.1)
    fixed.command([0.9, 0.9, 0.9])
    assert fixed.fallback().tolist() == [0.5, -0.5, 0.0]  # at once, not rate-limited
    assert fixed.command([0.0, 0.0, 0.0])[0].tolist() == [0.4, -0.4, 0.0]  # from the safe one
    assert CommandGuard(BOUNDS, 'silent', [0.0], 0.0).fallback() is None
    assert CommandGuard(BOUNDS, 'fixed', [0.0], 0.0).safe.tolist() == [0.0, 0.0, 0.0]
    for behaviour, safe, error in (('stop', [0.0], 'safe_behaviour must be one of'),
                                   ('fixed', [0.0, 0.0], 'safe_command has 2 values'),
                                   ('fixed', [math.nan], 'not within the bounds')):
        with pytest.raises(ValueError, match=error):
            CommandGuard(BOUNDS, behaviour, safe, 0.0)


def test_the_transition_before_a_fallback_is_dropped_and_recording_goes_on():
    tracker = EpisodeTracker(3, EvaluationSchedule(0, 0, 0), first_observation_starts_episode=True)
    action = np.zeros(3, dtype=np.float32)
    tracker.start(0)
    for k in range(8):
        bad = k == 3
        tracker.observation(None if bad else np.full(16, k, dtype=np.float32))
        if bad:
            tracker.interrupt()  # what the node does when it sends the safe behaviour
        else:
            tracker.acted(tracker.decision(), action, 1)
    # 0 -> 1 and 1 -> 2 recorded; 2's action was followed by the bad observation 3: its
    # transition is dropped; 4 -> 5 recorded; 5 -> 6 waits until observation 6 is known not to
    # be the episode's final one (LAG).
    steps = [int(row[3]) for row in tracker.rows]
    assert steps == [0, 1, 4] and tracker.counts['dropped_interrupted'] == 1
    assert [int(row[1]) for row in tracker.rows] == [0, 1, 2]  # seq has no gap
    np.testing.assert_array_equal(tracker.rows[2][6:22], np.full(16, 4.0))


def test_the_outbox_holds_messages_until_a_reader_matched():
    client = RosClient('outbox_test', ROS_ENV)
    try:
        publisher = client.node.create_publisher(String, '/outbox_test', QOS)
        outbox = Outbox(publisher, lambda text: String(data=text), limit=3)
        outbox.send(['a', 'b', 'c', 'd'])  # nobody reads: held, the oldest beyond 3 dropped
        assert list(outbox.held) == ['b', 'c', 'd'] and outbox.dropped == 1
        got = []
        client.node.create_subscription(String, '/outbox_test', lambda msg: got.append(msg.data),
                                        QOS)
        deadline = time.monotonic() + 10.0
        client.spin_until(lambda: publisher.get_subscription_count() > 0,
                          deadline - time.monotonic())
        outbox.send(['e'])
        client.spin_until(lambda: len(got) >= 4, deadline - time.monotonic())
        assert got == ['b', 'c', 'd', 'e'] and not outbox.held
    finally:
        client.close()
