"""
sim_bridge.messages: what the bridge publishes carries each task's observation exactly.

Messages go through rclpy's CDR serialisation and back, as over DDS, and the observation is
rebuilt from them with the task's own observation_from_state.
"""

import array

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sim_bridge.messages import command_message, command_values, StateMessages
from sim_bridge.tasks import make_task, push
from std_msgs.msg import Float64MultiArray


def _rebuild(task, steps=7):
    env = make_task(task, seed=1)
    for _ in range(steps):
        observation, *_ = env.step(env.action_space.sample())
    builder = StateMessages(env)
    received = {}
    for topic, msg in builder.messages(env.robot_state(), 1_700_000_000_123_456_789):
        assert msg.header.stamp.sec == 1_700_000_000 and msg.header.stamp.nanosec == 123_456_789
        received[topic.name] = deserialize_message(serialize_message(msg), topic.cls)
    return env, builder, received, observation


@pytest.mark.parametrize('task, topics, extra_joints', [
    ('push', ['joint_states', 'puck_pose', 'goal_point'], []),
    ('hopper', ['joint_states', 'base_pose'], ['rootx', 'rootz', 'rooty']),
    ('ant', ['joint_states', 'base_pose', 'base_twist'], [])])
def test_observation_is_rebuilt_from_the_messages(task, topics, extra_joints):
    env, builder, received, observation = _rebuild(task)
    assert [t.name for t in builder.topics] == topics
    joints = received['joint_states']
    assert list(joints.name) == list(env.joint_names) + extra_joints
    assert isinstance(joints.position, array.array)  # rclpy's own storage: no per-item check
    rebuild = (push.observation_from_state if task == 'push' else env.observation_from_state)
    np.testing.assert_allclose(rebuild(builder.state(received)), observation, rtol=0, atol=1e-6)


def test_joint_order_on_the_wire_does_not_matter():
    env, builder, received, observation = _rebuild('push')
    joints = received['joint_states']
    order = [2, 0, 1]
    joints.name = [joints.name[i] for i in order]
    joints.position = [joints.position[i] for i in order]
    joints.velocity = [joints.velocity[i] for i in order]
    np.testing.assert_allclose(push.observation_from_state(builder.state(received)), observation,
                               rtol=0, atol=1e-6)


def test_command_round_trip_keeps_values_and_joint_label():
    msg = deserialize_message(serialize_message(
        command_message(np.array([0.5, -2.0, 1e-3]), 'a,b,c')), Float64MultiArray)
    values, label = command_values(msg)
    assert values.tolist() == [0.5, -2.0, 1e-3] and label == 'a,b,c'
