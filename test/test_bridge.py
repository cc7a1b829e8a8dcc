"""
The bridge node in lockstep mode, in its own process, driven by a plain rclpy client over DDS.

The client's expectations come from the task env itself: episode n of a bridge seeded with s is
the env reset with seed s and then n more times, stepped with the commands the client sent.
"""

import math
import signal

from bridge_fixtures import BridgeProcess, running_bridge, stamp_ns
from csil_ros.nodes import policy_parameters
import numpy as np
import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from sim_bridge.messages import QOS, recorded_qos
from sim_bridge.node import PARAMETERS
from sim_bridge.tasks import DEFAULT_TASK, make_task, push
import yaml

SEED = 3
PERIOD_NS = 50_000_000


@pytest.fixture(scope='module')
def bridge():
    """Start a lockstep bridge and a client; stop it with SIGINT and check it exits cleanly."""
    with running_bridge(signal.SIGINT, 'mode:=lockstep', f'seed:={SEED}',
                        'republish_period_s:=0.2') as client:
        yield client


def env_at(episode):
    """Return the push env in the state the bridge starts its episode ``episode`` in."""
    env = make_task('push')
    env.reset(seed=SEED)
    for _ in range(episode):
        env.reset()
    return env


def step_env(env, physical):
    """Step the env with a physical command the way the bridge does (clamp, then scale)."""
    low, high = np.array(env.action_bounds.low), np.array(env.action_bounds.high)
    physical = np.clip(physical, low, high)
    return env.step(2.0 * (physical - low) / (high - low) - 1.0)


def assert_state(joints, env):
    state = env.robot_state()
    np.testing.assert_allclose(joints.position, state['joint_position'], rtol=0, atol=1e-12)
    np.testing.assert_allclose(joints.velocity, state['joint_velocity'], rtol=0, atol=1e-12)


def current_episode(client):
    return max(e['episode'] for e in client.events if e['event'] == 'start')  # late ones too


def test_reset_ends_the_episode_and_publishes_the_first_observation(bridge):
    bridge.reset()  # the first start event was published before this client was there
    before = current_episode(bridge)
    bridge.step([0.1, 0.1, 0.1])
    response = bridge.reset()
    assert response.success and str(before + 1) in response.message
    assert bridge.events[-2]['event'] == 'end' and bridge.events[-2]['episode'] == before
    assert bridge.events[-2]['truncated'] and not bridge.events[-2]['terminated']
    assert bridge.events[-1] == {'event': 'start', 'episode': before + 1}
    assert bridge.spin_until(lambda: bridge.goals and bridge.pucks)
    joints = bridge.joints[-1]
    assert list(joints.name) == push.JOINT_NAMES and len(joints.effort) == 3
    env = env_at(before + 1)
    assert_state(joints, env)
    state = env.robot_state()
    assert bridge.pucks[-1].header.frame_id == 'table'
    assert bridge.pucks[-1].pose.position.x == pytest.approx(state['object_pose'][0][0], abs=1e-12)
    assert bridge.goals[-1].point.y == pytest.approx(state['goal_position'][1], abs=1e-12)


def test_each_command_advances_exactly_one_step(bridge):
    bridge.reset()
    env = env_at(current_episode(bridge))
    first = bridge.joints[-1]
    commands = [[0.5, -0.3, 0.2], [1.0, 0.0, -1.0], [-0.2, 0.4, 0.0]]
    for index, command in enumerate(commands, 1):
        count = len(bridge.joints)
        joints = bridge.step(command)
        step_env(env, command)
        # One new observation (the first one may also have been republished meanwhile).
        assert [m for m in bridge.joints[count:] if stamp_ns(m) != stamp_ns(first)] == [joints]
        assert stamp_ns(joints) - stamp_ns(first) == index * PERIOD_NS  # simulated time
        assert_state(joints, env)
    count = len(bridge.joints)
    bridge.spin_for(0.4)  # twice the republish period: a stepped episode is not republished
    assert len(bridge.joints) == count


def test_out_of_bound_commands_are_clamped(bridge):
    bridge.reset()
    env = env_at(current_episode(bridge))
    clamped = int(bridge.fresh_diagnostics()['clamped_commands'])
    joints = bridge.step([10.0, -10.0, 0.5])
    step_env(env, [2.0, -2.0, 0.5])
    assert_state(joints, env)
    assert int(bridge.fresh_diagnostics()['clamped_commands']) == clamped + 1


def test_malformed_commands_are_refused_and_counted(bridge):
    bridge.reset()
    env = env_at(current_episode(bridge))
    before = bridge.fresh_diagnostics()
    last = bridge.joints[-1]
    malformed = [([1.0, 2.0], None), ([math.nan, 0.0, 0.0], None), ([0.0, math.inf, 0.0], None),
                 ([0.1, 0.2, 0.3], 'wrist_joint,elbow_joint,shoulder_joint'), ([], None)]
    for values, label in malformed:
        answer = bridge.step(values, label, moves=False)  # answered with the unchanged one
        assert stamp_ns(answer) == stamp_ns(last)
        assert list(answer.position) == list(last.position)
    after = bridge.fresh_diagnostics()
    for key, added in (('refused_wrong_length', 2), ('refused_non_finite', 2),
                       ('refused_mislabelled', 1), ('refused_commands', 5),
                       ('applied_commands', 0)):
        assert int(after[key]) - int(before[key]) == added, key
    joints = bridge.step([0.3, 0.2, 0.1], label=','.join(push.JOINT_NAMES))  # still steps
    step_env(env, [0.3, 0.2, 0.1])
    assert_state(joints, env)


def test_time_limit_ends_the_episode_and_the_next_command_starts_the_next(bridge):
    bridge.reset()
    episode = current_episode(bridge)
    env = env_at(episode)
    total = 0.0
    for _ in range(push.MAX_EPISODE_STEPS):
        last = bridge.step([0.0, 0.3, -0.3])
        _, reward, _, _, info = step_env(env, [0.0, 0.3, -0.3])
        total += float(reward)
    assert bridge.spin_until(lambda: bridge.events[-1]['event'] == 'end')
    end = bridge.events[-1]
    assert end == {'event': 'end', 'episode': episode, 'success': info['success'],
                   'return': pytest.approx(total, abs=1e-9), 'terminated': False,
                   'truncated': True, 'steps': push.MAX_EPISODE_STEPS}
    first = bridge.step([2.0, 2.0, 2.0])  # answers the last observation: not applied
    # The start event travels on its own topic: DDS orders nothing across topics.
    assert bridge.spin_until(
        lambda: bridge.events[-1] == {'event': 'start', 'episode': episode + 1})
    assert stamp_ns(first) - stamp_ns(last) == PERIOD_NS  # the reset takes one period
    assert_state(first, env_at(episode + 1))


def test_first_observation_is_republished_until_the_first_command(bridge):
    bridge.reset()
    count, stamp = len(bridge.joints), stamp_ns(bridge.joints[-1])
    bridge.spin_for(0.7)  # republish_period_s is 0.2 here
    republished = bridge.joints[count:]
    assert len(republished) >= 2
    assert all(stamp_ns(msg) == stamp for msg in republished)


def test_offered_qos_is_what_the_recorder_writes(bridge):
    for topic in ('/joint_states', '/puck_pose', '/goal_point', '/episode_event'):
        infos = bridge.node.get_publishers_info_by_topic(topic)
        assert len(infos) == 1, topic
        assert recorded_qos(infos[0].qos_profile) == recorded_qos(QOS), topic


def _set(bridge, name, value):
    kinds = {str: ('string_value', ParameterType.PARAMETER_STRING),
             float: ('double_value', ParameterType.PARAMETER_DOUBLE)}
    field, kind = kinds[type(value)]
    client = bridge.node.create_client(SetParameters, '/sim_bridge/set_parameters')
    assert client.wait_for_service(timeout_sec=10)
    request = SetParameters.Request(parameters=[Parameter(
        name=name, value=ParameterValue(type=kind, **{field: value}))])
    # "Service ready" means this client matched the server, not the server this client: a
    # first request can be lost, so it goes again (setting a parameter twice is the same).
    futures = []
    for _ in range(5):
        futures.append(client.call_async(request))
        if bridge.spin_until(lambda: any(f.done() for f in futures), 2.0):
            break
    bridge.node.destroy_client(client)
    done = [f for f in futures if f.done()]
    assert done, 'no answer to set_parameters'
    return done[0].result().results[0]


def test_read_only_parameters_cannot_change_and_others_can(bridge):
    assert not _set(bridge, 'mode', 'realtime').successful
    assert not _set(bridge, 'control_rate_hz', 100.0).successful
    assert not _set(bridge, 'warn_throttle_s', -1.0).successful  # outside its range
    assert _set(bridge, 'warn_throttle_s', 1.0).successful


def test_config_file_documents_every_parameter_with_its_default():
    config = yaml.safe_load(BridgeProcess.config.read_text())
    assert config == {'sim_bridge': {'ros__parameters': {
        name: default for name, (default, *_) in PARAMETERS.items()}}}


def test_a_bridge_and_a_policy_node_started_without_a_task_agree_on_the_default():
    assert PARAMETERS['task'][0] == DEFAULT_TASK
    assert policy_parameters.PARAMETERS['contract'][0] == DEFAULT_TASK  # config/contracts/<task>


def test_bad_parameters_fail_clearly():
    # A name the node checks itself, and a value outside a declared range.
    cases = {'task:=no_such_task': "unknown task 'no_such_task'",
             'seed:=-1': 'Parameter seed out of range'}
    processes = {parameter: BridgeProcess(parameter) for parameter in cases}
    for parameter, process in processes.items():
        try:
            code = process.process.wait(timeout=60)
        finally:
            process.stop(signal.SIGKILL)
        output = process.output()
        assert code == 1 and cases[parameter] in output, output
        assert 'Traceback' not in output, output
