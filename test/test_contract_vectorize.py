"""One message -> vector path: an rclpy message and its rosbags-deserialized twin agree."""

from types import SimpleNamespace

from csil_ros.contract import (compile_contract, contract_from_dict, LiveObservation,
                               load_contract, VectorizeError)
from csil_ros.importer.typestores import CdrDecoder
from import_fixtures import JAZZY, joint_state, point, pose, PUSH_CONTRACT
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu, JointState, MagneticField
from sim_bridge.tasks.push import observation_from_state
from std_msgs.msg import Float64MultiArray

SENSORS = {
    'control_rate_hz': 50,
    'observation': [
        {'name': 'arm', 'topic': 'joints', 'type': 'sensor_msgs/msg/JointState',
         'joints': ['wrist', 'base'], 'fields': ['position', 'velocity', 'effort']},
        {'name': 'accel', 'topic': 'imu', 'type': 'sensor_msgs/msg/Imu',
         'field': 'linear_acceleration', 'scale': 0.5},
        {'name': 'imu_rest', 'topic': 'imu', 'type': 'sensor_msgs/msg/Imu',
         'fields': ['orientation.w', 'orientation_covariance[0:9:4]', 'angular_velocity.z',
                    'orientation_covariance[-1]']},
        {'name': 'field', 'topic': 'mag', 'type': 'sensor_msgs/msg/MagneticField',
         'fields': ['magnetic_field', 'magnetic_field_covariance'],
         'scale': [1, 2, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1]},
        {'name': 'stamp', 'topic': 'mag', 'type': 'sensor_msgs/msg/MagneticField',
         'fields': ['header.stamp.sec', 'header.stamp.nanosec']},
    ],
    'action': {'topic': 'cmd', 'type': 'std_msgs/msg/Float64MultiArray',
               'fields': ['data[1:3]', 'data[0]'], 'low': [-1, -1, -1], 'high': [1, 1, 1]},
    'episodes': {'mode': 'bag'},
}


def sensor_messages(seed):
    rng = np.random.default_rng(seed)
    joints = JointState()
    joints.name = ['elbow', 'base', 'wrist']  # not the contract's order, and one extra
    joints.position, joints.velocity, joints.effort = (list(rng.normal(size=3)) for _ in 'pve')
    imu = Imu()
    imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z = \
        rng.normal(size=3)
    imu.orientation.w = 0.5
    imu.orientation_covariance = rng.normal(size=9)
    imu.angular_velocity.z = 3.0
    mag = MagneticField()
    mag.header.stamp.sec, mag.header.stamp.nanosec = 12, 345
    mag.magnetic_field.x, mag.magnetic_field.y, mag.magnetic_field.z = rng.normal(size=3)
    mag.magnetic_field_covariance = rng.normal(size=9)
    cmd = Float64MultiArray()
    cmd.data = list(rng.normal(size=4))
    return {'/joints': joints, '/imu': imu, '/mag': mag, '/cmd': cmd}


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_rclpy_message_and_rosbags_deserialized_message_give_the_same_vector(seed):
    compiled = compile_contract(contract_from_dict(SENSORS))
    readers = dict(compiled.observation_topics, **{'/cmd': compiled.action})
    for topic, live in sensor_messages(seed).items():
        msgtype = compiled.contract.topics()[topic]
        from_bag = JAZZY.deserialize_cdr(serialize_message(live), msgtype)
        assert type(from_bag).__module__ != type(live).__module__  # really two kinds of object
        np.testing.assert_array_equal(readers[topic](live), readers[topic](from_bag))
    live = sensor_messages(seed)
    vector = readers['/joints'](live['/joints'])
    # Contract order (wrist, base) per field, whatever order the message names the joints in.
    np.testing.assert_array_equal(vector, [
        live['/joints'].position[2], live['/joints'].position[1],
        live['/joints'].velocity[2], live['/joints'].velocity[1],
        live['/joints'].effort[2], live['/joints'].effort[1]])
    imu = live['/imu']
    np.testing.assert_array_equal(readers['/imu'](imu), [
        0.5 * imu.linear_acceleration.x, 0.5 * imu.linear_acceleration.y,
        0.5 * imu.linear_acceleration.z, 0.5, *imu.orientation_covariance[[0, 4, 8]], 3.0,
        imu.orientation_covariance[8]])
    mag = live['/mag']
    np.testing.assert_array_equal(readers['/mag'](mag)[:3], [
        mag.magnetic_field.x, 2 * mag.magnetic_field.y, 3 * mag.magnetic_field.z])
    np.testing.assert_array_equal(readers['/mag'](mag)[-2:], [12, 345])
    np.testing.assert_array_equal(readers['/cmd'](live['/cmd']), np.asarray(live['/cmd'].data)[
        [1, 2, 0]])


def test_fast_cdr_padding_from_rclpy_is_decoded_like_rosbags_would_without_it():
    live = joint_state(7, [1.0, 2.0, 3.0], [0.1, 0.2, 0.3])  # effort empty: Fast-CDR pads it
    raw = serialize_message(live)
    with pytest.raises(Exception, match='size mismatch'):
        JAZZY.deserialize_cdr(raw, 'sensor_msgs/msg/JointState')
    decode = CdrDecoder(JAZZY, 'sensor_msgs/msg/JointState')
    decoded = decode(raw)
    assert decode.padded == 1
    assert list(decoded.name) == list(live.name) and list(decoded.effort) == []
    np.testing.assert_array_equal(decoded.position, live.position)
    # A definition that does not fit the bytes still fails: a Header is not a JointState.
    with pytest.raises(Exception, match='bytes are left|could not deserialize'):
        CdrDecoder(JAZZY, 'std_msgs/msg/Header')(raw)


def test_any_object_with_the_attributes_works():
    compiled = compile_contract(contract_from_dict(SENSORS))
    plain = SimpleNamespace(name=['base', 'wrist'], position=[1.0, 2.0], velocity=(3.0, 4.0),
                            effort=np.array([5.0, 6.0]))
    np.testing.assert_array_equal(compiled.observation_topics['/joints'](plain),
                                  [2, 1, 4, 3, 6, 5])


def test_messages_that_do_not_fit_raise_naming_the_feature_and_field():
    compiled = compile_contract(contract_from_dict(SENSORS))
    joints = compiled.observation_topics['/joints']
    with pytest.raises(VectorizeError, match=r"arm \(/joints, .*joint 'wrist' is not in the "
                                             r'message \(it names base, elbow\)'):
        joints(SimpleNamespace(name=['base', 'elbow'], position=[1, 2], velocity=[1, 2],
                               effort=[1, 2]))
    with pytest.raises(VectorizeError, match='velocity has 0 values for 2 joint names'):
        joints(SimpleNamespace(name=['base', 'wrist'], position=[1, 2], velocity=[],
                               effort=[1, 2]))
    with pytest.raises(VectorizeError, match=r'data has 2 values, the contract reads '
                                             r'data\[1\]..data\[2\]'):
        compiled.action(SimpleNamespace(data=[1.0, 2.0]))


def test_live_observation_is_the_push_tasks_own_observation():
    compiled = compile_contract(load_contract(PUSH_CONTRACT))
    live = LiveObservation(compiled)
    state = {'joint_position': np.array([-1.1, 1.8, 0.9]),
             'joint_velocity': np.array([0.3, -0.2, 0.1]),
             'object_pose': (np.array([0.38, 0.05, 0.02]), np.array([1.0, 0, 0, 0])),
             'goal_position': np.array([0.45, -0.02, 0.0])}
    live.update('/joint_states', joint_state(0, state['joint_position'],
                                             state['joint_velocity'], order=(2, 0, 1)))
    live.update('/puck_pose', pose(*state['object_pose'][0][:2]))
    assert not live.ready()
    with pytest.raises(VectorizeError, match='no message yet on /goal_point'):
        live.observation()
    live.update('/goal_point', point(*state['goal_position'][:2]))
    assert live.ready()
    observation = live.observation()
    assert observation.dtype == np.float32 and observation.shape == (16,)
    np.testing.assert_allclose(observation, observation_from_state(state), rtol=0, atol=1e-6)
