"""
The importer on bags written by real ROS tools (../shared/testdata/bags, see its PROVENANCE.md).

Each bag is copied to tmp_path first. The tests skip, saying why, where the folder is absent.
"""

import json

from csil_ros.core.data import DemonstrationSet
from csil_ros.importer.cli import main
from csil_ros.importer.reader import Bag
from import_fixtures import real_bag
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_typestore, Stores

PY = 'rosbag2/rosbag2_py/test/resources'
TESTS = 'rosbag2/rosbag2_tests/resources'
TRANSPORT = 'rosbag2/rosbag2_transport/test/resources'
CPP_BAGS = 'rosbag2/rosbag2_cpp/test/rosbag2_cpp/bags'


def contract_file(tmp_path, observation, action, low, high, rate=1.0, **extra):
    path = tmp_path / 'contract.json'  # JSON is YAML too
    path.write_text(json.dumps({
        'control_rate_hz': rate, 'observation': observation,
        'action': dict(action, low=low, high=high), 'episodes': {'mode': 'bag'}, **extra}))
    return path


def temperature(**extra):
    return {'name': 'temperature', 'topic': 'my_temperature',
            'type': 'sensor_msgs/msg/Temperature', 'field': 'temperature', **extra}


MAGNET = {'topic': 'my_magnetic_field', 'type': 'sensor_msgs/msg/MagneticField',
          'field': 'magnetic_field'}


def run(capsys, bag, contract, tmp_path, *extra):
    rc = main([str(bag), '--contract', str(contract), '-o', str(tmp_path / 'out.safetensors'),
               *extra])
    out, err = capsys.readouterr()
    assert 'Traceback' not in out + err
    return rc, out, err


def test_jazzy_recording_without_an_action_topic_gets_a_clear_error(tmp_path, capsys):
    bag = real_bag(tmp_path, 'jazzy_recording/hardcodedRosbag')
    contract = contract_file(tmp_path, [temperature(), dict(MAGNET, name='field')],
                             {'topic': 'heater_command', 'type': 'std_msgs/msg/Float64MultiArray',
                              'field': 'data[0]'}, [0], [1])
    rc, out, err = run(capsys, bag, contract, tmp_path)
    assert rc == 1 and out == ''
    assert ('the contract reads /heater_command (std_msgs/msg/Float64MultiArray) for the action, '
            'but the bag has no such topic. The bag has: /my_magnetic_field '
            '(sensor_msgs/msg/MagneticField, 17 messages); /my_temperature '
            '(sensor_msgs/msg/Temperature, 17 messages)') in err


def expected_hold(bag, is_ros1):
    """Temperatures as of each magnetic-field message, read independently with AnyReader."""
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([bag], default_typestore=None if is_ros1 else store) as reader:
        series = {'/my_temperature': [], '/my_magnetic_field': []}
        for conn, stamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            series[conn.topic].append((stamp, msg))
    rows, actions = [], []
    for stamp, msg in series['/my_magnetic_field']:
        earlier = [m.temperature for t, m in series['/my_temperature'] if t <= stamp]
        if earlier:
            rows.append(earlier[-1])
            actions.append([msg.magnetic_field.x, msg.magnetic_field.y, msg.magnetic_field.z])
    return np.array(rows), np.array(actions)


@pytest.mark.parametrize('relative, transitions', [
    ('jazzy_recording/hardcodedRosbag', 16), ('jazzy_recording/ros1_fake_sensors.bag', 9)])
def test_real_sensor_recordings_import_with_the_magnetic_field_as_action(tmp_path, capsys,
                                                                         relative, transitions):
    bag = real_bag(tmp_path, relative)
    contract = contract_file(tmp_path, [temperature()], MAGNET, [-10] * 3, [10] * 3)
    rc, out, err = run(capsys, bag, contract, tmp_path)
    assert rc == 0, err
    assert f'1 episodes, {transitions} transitions' in out
    assert '1 steps trimmed: at episode starts, before every observation topic had a sample' in out
    data = DemonstrationSet.load(tmp_path / 'out.safetensors')
    temperatures, magnet = expected_hold(bag, relative.endswith('.bag'))
    np.testing.assert_allclose(data.observation[:, 0], temperatures[:transitions], rtol=1e-6)
    np.testing.assert_allclose(data.action, np.clip(magnet[:transitions] / 10, -1, 1), rtol=1e-6)


def test_zero_header_stamps_of_the_real_recording_are_refused(tmp_path, capsys):
    bag = real_bag(tmp_path, 'jazzy_recording/hardcodedRosbag')
    contract = contract_file(tmp_path, [temperature(stamps='header')], MAGNET, [-10] * 3,
                             [10] * 3)
    rc, _, err = run(capsys, bag, contract, tmp_path)
    assert rc == 1
    assert ('every header stamp on /my_temperature is zero (its publisher does not set them); '
            'use stamps: receive for it') in err


@pytest.mark.parametrize('relative, files, total', [
    (f'{PY}/mcap/wbag', 5, 6074), (f'{PY}/sqlite3/wbag', 5, 6074),
    (f'{PY}/mcap/reindex_test_bags/multiple_files', 3, 3177),
    (f'{PY}/sqlite3/reindex_test_bags/multiple_files', 3, 3177)])
def test_split_bags_and_folders_without_metadata_decode_every_message(tmp_path, capsys,
                                                                      relative, files, total):
    bag = real_bag(tmp_path, relative)
    with Bag(bag) as opened:
        assert len(opened.files) == files
        wanted = set(opened.topics)
        counts = {}
        for part in opened.read(wanted):
            for topic, (times, _) in part.messages.items():
                counts[topic] = counts.get(topic, 0) + len(times)
        assert counts == {name: info.declared for name, info in opened.topics.items()}
        assert sum(counts.values()) == total
        assert ('no metadata.yaml' in ' '.join(opened.notes)) == ('multiple_files' in relative)
    topic = sorted(wanted)[0]
    contract = contract_file(tmp_path, [{'name': 'text', 'topic': topic,
                                         'type': 'std_msgs/msg/String', 'field': 'data'}],
                             {'topic': topic, 'type': 'std_msgs/msg/String', 'field': 'data'},
                             [0], [1])
    rc, _, err = run(capsys, bag, contract, tmp_path)
    assert rc == 1
    assert "field path 'data': data is a string, not a number" in err


def test_empty_bag_is_refused(tmp_path, capsys):
    bag = real_bag(tmp_path, 'rosbag2/ros2bag/test/resources/empty_bag')
    contract = contract_file(tmp_path, [temperature()], MAGNET, [-1] * 3, [1] * 3)
    rc, _, err = run(capsys, bag, contract, tmp_path)
    assert rc == 1
    assert ('empty_bag is an empty bag: it declares no messages (topics: /parameter_events '
            '(rcl_interfaces/msg/ParameterEvent, 0 messages); /rosout (rcl_interfaces/msg/Log, '
            '0 messages))') in err


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_wrong_serialization_format_is_refused(tmp_path, capsys, storage):
    bag = real_bag(tmp_path, f'{TESTS}/{storage}/wrong_rmw_test')
    contract = contract_file(tmp_path, [{'name': 'x', 'topic': 'test_topic',
                                         'type': 'test_msgs/msg/BasicTypes',
                                         'field': 'float64_value'}],
                             {'topic': 'test_topic', 'type': 'test_msgs/msg/BasicTypes',
                              'field': 'int32_value'}, [-1], [1])
    rc, _, err = run(capsys, bag, contract, tmp_path)
    assert rc == 1
    assert "wrong_rmw_test: unsupported serialization format 'wrong_format'" in err
    assert 'csil_ros reads CDR (ROS 2) and ROS 1 bags' in err


BASIC = ([{'name': 'b', 'topic': 'b_basictypes', 'type': 'test_msgs/msg/BasicTypes',
           'fields': ['float64_value', 'int32_value', 'uint8_value']}],
         {'topic': 'b_basictypes', 'type': 'test_msgs/msg/BasicTypes', 'field': 'float32_value'},
         [-1], [1], 500)
LOG = ([{'name': 'log', 'topic': 'rosout', 'type': 'rcl_interfaces/msg/Log',
         'fields': ['level', 'line', 'stamp.sec']}],
       {'topic': 'rosout', 'type': 'rcl_interfaces/msg/Log', 'field': 'level'}, [0], [50], 2)
NO_DEFINITION = 'which is not a ROS 2 Jazzy type, and the bag carries no definition of it'


@pytest.mark.parametrize('relative, spec, transitions, error', [
    (f'{PY}/mcap/convert_a', BASIC, 50, None),
    (f'{PY}/sqlite3/convert_a', BASIC, None, NO_DEFINITION),
    (f'{TRANSPORT}/mcap/rewriter_a', BASIC, 50, None),
    (f'{TRANSPORT}/sqlite3/rewriter_a', BASIC, None, NO_DEFINITION),
    (f'{PY}/mcap/talker', LOG, 10, None),
    (f'{PY}/sqlite3/talker', LOG, 10, None),
])
def test_silent_zero_bags_never_succeed_on_zero(tmp_path, capsys, relative, spec, transitions,
                                                error):
    bag = real_bag(tmp_path, relative)
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert reader.message_count > 0 and sum(1 for _ in reader.messages()) == 0  # the trap
    rc, out, err = run(capsys, bag, contract_file(tmp_path, *spec[:4], rate=spec[4]), tmp_path)
    if error:
        assert rc == 1 and error in err
        return
    assert rc == 0, err
    assert f'1 episodes, {transitions} transitions' in out
    assert "disagree on the QoS of /rosout; rosbags' folder reader yields 0 messages" in out \
        if 'talker' in relative else 'disagree on the QoS of b_basictypes' in out
    data = DemonstrationSet.load(tmp_path / 'out.safetensors')
    report = data.metadata['drop_report']['bags'][0]
    assert sum(report['decoded'].values()) > 0 and len(data.observation) == transitions
    assert data.obs_dim == 3 and data.action_dim == 1  # one topic is observation and action


def one_topic(topic, msgtype, fields, action_field, low, high, rate):
    """Return (observation, action, low, high, rate) reading one topic for both."""
    return ([{'name': 'x', 'topic': topic, 'type': msgtype, 'fields': fields}],
            {'topic': topic, 'type': msgtype, 'field': action_field}, low, high, rate)


ARRAYS = one_topic('array_topic', 'test_msgs/msg/Arrays',
                   ['float64_values', 'int32_values[1]'], 'float32_values[0]', [-10], [10], 20)
# The bag spells the type the old way, test_msgs/BasicTypes; the contract may use either.
SEEK = one_topic('topic1', 'test_msgs/BasicTypes', ['int32_value', 'float64_value'],
                 'int32_value', [-100], [100], 10)
SERVICE = one_topic('/test_service1/_service_event', 'test_msgs/srv/BasicTypes_Event',
                    ['info.event_type'], 'info.event_type', [0], [3], 10)
PARAMETERS = one_topic('parameter_events', 'rcl_interfaces/msg/ParameterEvent',
                       ['stamp.sec', 'stamp.nanosec'], 'stamp.nanosec', [0], [1e9], 10)


@pytest.mark.parametrize('relative, spec, transitions, error', [
    (f'{TESTS}/mcap/cdr_test', ARRAYS, 4, None),
    (f'{TESTS}/sqlite3/cdr_test', ARRAYS, 4, None),
    (f'{TRANSPORT}/mcap/test_bag_for_seek', SEEK, 5, None),
    (f'{TRANSPORT}/sqlite3/test_bag_for_seek', SEEK, None,
     'topic topic1 has type test_msgs/BasicTypes, ' + NO_DEFINITION),
    (f'{TESTS}/mcap/bag_with_topics_and_service_events', SERVICE, None,
     'which is not a ROS 2 Jazzy type, and its embedded definition does not parse'),
    (f'{CPP_BAGS}/only_topics.mcap', PARAMETERS, 7, None),
    (f'{CPP_BAGS}/topics_and_services.db3', PARAMETERS, 7, None),
    (f'{CPP_BAGS}/topics_and_services.mcap', PARAMETERS, 7, None),
])
def test_bag_definitions_old_type_names_and_single_storage_files(tmp_path, capsys, relative, spec,
                                                                 transitions, error):
    bag = real_bag(tmp_path, relative)
    rc, out, err = run(capsys, bag, contract_file(tmp_path, *spec[:4], rate=spec[4]), tmp_path)
    if error:
        assert rc == 1 and error in err
        return
    assert rc == 0, err
    assert f'1 episodes, {transitions} transitions' in out
    data = DemonstrationSet.load(tmp_path / 'out.safetensors')
    expected = {id(ARRAYS): ['x/float64_values[0]', 'x/float64_values[1]', 'x/float64_values[2]',
                             'x/int32_values[1]'],
                id(SEEK): ['x/int32_value', 'x/float64_value'],
                id(PARAMETERS): ['x/stamp.sec', 'x/stamp.nanosec']}[id(spec)]
    assert data.metadata['observation_labels'] == expected and data.obs_dim == len(expected)
