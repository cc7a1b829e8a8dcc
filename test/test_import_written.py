"""
The importer on bags written here: rclpy-serialized messages, irregular rates with jitter.

The expected data are recomputed independently: a LiveObservation (the policy node's path) is
fed the same rclpy messages in time order, and read at each command, as a node would.
"""

import io
import json

from csil_ros.contract import compile_contract, contract_from_dict, LiveObservation
from csil_ros.contract import load_contract
from csil_ros.core.data import DemonstrationSet
from csil_ros.importer.cli import main
from csil_ros.importer.pipeline import import_bag
from csil_ros.importer.report import Report
from import_fixtures import BagWriter, command, joint_state, push_bag, PUSH_CONTRACT, SECOND
import numpy as np
import pytest
from sensor_msgs.msg import MagneticField, Temperature
from std_msgs.msg import Bool, Empty
from tqdm import tqdm
import yaml


def run(capsys, *args):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert 'Traceback' not in out + err
    return rc, out, err


def expected_episodes(truth, compiled):
    """Replay the messages into a LiveObservation; return per episode (obs, physical actions)."""
    events = sorted((t, topic, msg) for topic in ('joint_states', 'puck_pose', 'goal_point',
                                                  'command') for t, msg in truth[topic])
    episodes = []
    for start, end, _ in truth['episodes']:
        live = LiveObservation(compiled)
        observations, actions = [], []
        inside = [e for e in events if start <= e[0] <= end]
        for t, topic, msg in inside:
            if topic == 'command':
                observations.append(live.observation())
                actions.append(np.asarray(msg.data[:3]))
            else:
                live.update('/' + topic, msg)
        final = min(max(t for t, topic, _ in inside if topic == 'command') + SECOND // 20, end)
        live = LiveObservation(compiled)
        for t, topic, msg in inside:
            if t <= final and topic != 'command':
                live.update('/' + topic, msg)
        observations.append(live.observation())
        episodes.append((np.array(observations), np.array(actions)))
    return episodes


@pytest.mark.parametrize('storage, compression', [
    ('mcap', None), ('mcap', 'storage'), ('sqlite3', None), ('sqlite3', 'message'),
    ('mcap', 'file')])
def test_push_bag_imports_what_a_live_node_would_have_seen(tmp_path, capsys, storage,
                                                           compression):
    truth = push_bag(tmp_path / 'bag', episodes=3, steps=20, storage=storage,
                     compression=compression, terminated=(1,))
    output = tmp_path / 'demos.safetensors'
    rc, out, err = run(capsys, tmp_path / 'bag', '--contract', PUSH_CONTRACT, '-o', output)
    assert rc == 0, err
    assert f'wrote {output}: 3 episodes, 60 transitions (1 episodes terminal, 2 truncated)' in out
    data = DemonstrationSet.load(output)
    compiled = compile_contract(contract_from_dict(yaml.safe_load(PUSH_CONTRACT.read_text())))
    for index, (observations, physical) in enumerate(expected_episodes(truth, compiled)):
        rows = data.episode_index == index
        np.testing.assert_allclose(data.observation[rows], observations[:-1], atol=1e-6)
        np.testing.assert_allclose(data.next_observation[rows], observations[1:], atol=1e-6)
        np.testing.assert_allclose(data.action[rows], np.clip(physical / 2.0, -1, 1), atol=1e-6)
        np.testing.assert_array_equal(data.next_action[rows][:-1], data.action[rows][1:])
        assert list(data.next_action_valid[rows]) == [True] * 19 + [False]
        assert data.terminal[rows][-1] == (index == 1) and not data.terminal[rows][:-1].any()
        assert data.truncated[rows][-1] == (index != 1)
    meta = data.metadata
    assert meta['contract']['name'] == 'push' and meta['source_bags'] == [
        str((tmp_path / 'bag').resolve())]
    assert meta['observation_labels'][6:8] == ['fingertip[0]', 'fingertip[1]']
    assert meta['episodes'][1]['event']['terminated'] is True
    assert meta['drop_report']['clipped_action_values'] > 0  # commands go to 2.5 rad/s
    assert 'were outside the bounds and were clipped' in out
    assert 'observation (16 values), min .. max:' in out and 'puck/pose.position.x' in out


def test_nearest_and_drop_rules_and_a_gap_in_the_middle(tmp_path, capsys):
    push_bag(tmp_path / 'bag', episodes=3, steps=20, joint_gap_in=(1,))
    raw = yaml.safe_load(PUSH_CONTRACT.read_text())
    outputs = {}
    for rule in ('hold', 'nearest', 'drop'):
        # The 2 Hz goal is held; joints (100 Hz) and puck (20 Hz) follow the rule under test.
        raw['alignment'] = {'rule': rule, 'tolerance_s': 0.03}
        raw['observation'][4]['rule'] = 'hold'
        contract = tmp_path / f'{rule}.yaml'
        contract.write_text(yaml.safe_dump(raw))
        outputs[rule] = run(capsys, tmp_path / 'bag', '--contract', contract, '-o',
                            tmp_path / f'{rule}.safetensors')
    assert outputs['hold'][0] == 0 and '3 episodes, 60 transitions' in outputs['hold'][1]
    for rule in ('nearest', 'drop'):
        rc, out, _ = outputs[rule]
        assert rc == 0 and '2 episodes, 40 transitions' in out
        assert ('episode 1 (start 1002.050 s) (20 steps) rejected: /joint_states has no usable '
                'sample for step 5') in out
        assert f'({rule} rule, tolerance 0.03 s)' in out


def test_header_stamps_and_stamps_that_go_backwards(tmp_path, capsys):
    bag = BagWriter(tmp_path / 'bag')
    for episode in range(2):
        base = (10 + 5 * episode) * SECOND
        bag.add('/trigger', 'std_msgs/msg/Empty', base, Empty())
        for i in range(40):
            # Header stamps lag receive time by 3 ms; episode 1 has one stamp out of order.
            stamp = base + i * SECOND // 100 - 3_000_000
            if episode == 1 and i == 20:
                stamp -= SECOND // 10
            bag.add('/joints', 'sensor_msgs/msg/JointState', base + i * SECOND // 100,
                    joint_state(stamp, [i, 0, 0], [0, 0, 0]))
        for i in range(1, 8):
            bag.add('/cmd', 'std_msgs/msg/Float64MultiArray', base + i * SECOND // 20,
                    command([0.1 * i]))
    bag.close()
    contract = tmp_path / 'c.yaml'
    contract.write_text(yaml.safe_dump({
        'control_rate_hz': 20, 'alignment': {'stamps': 'header'},
        'observation': [{'name': 'q', 'topic': 'joints', 'type': 'sensor_msgs/msg/JointState',
                         'joints': ['shoulder_joint'], 'field': 'position'}],
        'action': {'topic': 'cmd', 'type': 'std_msgs/msg/Float64MultiArray', 'field': 'data[0]',
                   'stamps': 'receive', 'low': [-1], 'high': [1]},
        'episodes': {'mode': 'trigger', 'topic': 'trigger', 'type': 'std_msgs/msg/Empty'}}))
    rc, out, _ = run(capsys, tmp_path / 'bag', '--contract', contract, '-o',
                     tmp_path / 'o.safetensors')
    assert rc == 0 and '1 episodes, 7 transitions' in out
    assert ('episode (trigger 15.000 s) (7 steps) rejected: /joints: header stamps go backwards '
            'at 15.097 s (after 15.187 s, in the order received)') in out
    data = DemonstrationSet.load(tmp_path / 'o.safetensors')
    # With header stamps (3 ms early) the command at 50 ms reads the sample received at 50 ms.
    np.testing.assert_array_equal(data.observation[:, 0], [5, 10, 15, 20, 25, 30, 35])
    assert data.next_observation[-1, 0] == 39  # the last sample, within one control period


def test_gap_flag_and_bag_episode_modes(tmp_path, capsys):
    bag = BagWriter(tmp_path / 'bag', storage='sqlite3')
    rng = np.random.default_rng(3)
    t = SECOND
    for segment in range(3):
        bag.add('/active', 'std_msgs/msg/Bool', t - SECOND // 10, Bool(data=True))
        for i in range(15 + segment):
            t += SECOND // 10 + int(rng.uniform(-5e6, 5e6))
            temperature = Temperature(temperature=20.0 + i)
            bag.add('/temp', 'sensor_msgs/msg/Temperature', t - SECOND // 50, temperature)
            field = MagneticField()
            field.magnetic_field.x, field.magnetic_field.z = float(i), -float(i)
            bag.add('/mag', 'sensor_msgs/msg/MagneticField', t - SECOND // 40, field)
            bag.add('/heater', 'std_msgs/msg/Float64MultiArray', t, command([i / 20.0]))
        bag.add('/active', 'std_msgs/msg/Bool', t + SECOND // 20, Bool(data=False))
        t += 2 * SECOND
    bag.close()
    raw = {'control_rate_hz': 10,
           'observation': [
               {'name': 'temperature', 'topic': 'temp', 'type': 'sensor_msgs/msg/Temperature',
                'field': 'temperature'},
               {'name': 'field', 'topic': 'mag', 'type': 'sensor_msgs/msg/MagneticField',
                'field': 'magnetic_field'}],
           'action': {'topic': 'heater', 'type': 'std_msgs/msg/Float64MultiArray',
                      'field': 'data[0]', 'low': [0], 'high': [1]}}
    results = {}
    for mode, extra in [('gap', {'gap_s': 1.0}), ('bag', {}),
                        ('flag', {'topic': 'active', 'type': 'std_msgs/msg/Bool'})]:
        raw['episodes'] = {'mode': mode, **extra}
        contract = tmp_path / f'{mode}.yaml'
        contract.write_text(json.dumps(raw))
        rc, out, err = run(capsys, tmp_path / 'bag', '--contract', contract, '-o',
                           tmp_path / f'{mode}.safetensors')
        assert rc == 0, err
        results[mode] = DemonstrationSet.load(tmp_path / f'{mode}.safetensors')
    # One episode per segment (gap, flag: they agree) or one for the whole bag.
    assert [int(np.sum(results['gap'].episode_index == i)) for i in range(3)] == [15, 16, 17]
    np.testing.assert_array_equal(results['gap'].observation, results['flag'].observation)
    assert results['bag'].num_episodes == 1
    first = results['gap'].observation[:3]
    np.testing.assert_array_equal(first, [[20, 0, 0, 0], [21, 1, 0, -1], [22, 2, 0, -2]])
    np.testing.assert_allclose(results['gap'].action[:3, 0], [-1.0, -0.9, -0.8])


def split_bag(tmp_path, storage):
    """Join two recordings into one rosbag2 folder split over two storage files."""
    truths = [push_bag(tmp_path / f'part{i}', episodes=2, steps=10, storage=storage, seed=i,
                       start_s=1000 + 10 * i) for i in range(2)]
    folder = tmp_path / 'split'
    folder.mkdir()
    infos = []
    for i in range(2):
        part = tmp_path / f'part{i}'
        storage_file = next(p for p in part.iterdir() if p.name != 'metadata.yaml')
        storage_file.rename(folder / f'split_{i}{storage_file.suffix}')
        infos.append(yaml.safe_load((part / 'metadata.yaml').read_text())[
            'rosbag2_bagfile_information'])
    joined = dict(infos[0])
    joined['relative_file_paths'] = sorted(p.name for p in folder.iterdir())
    joined['files'] = [dict(info['files'][0], path=name)
                       for info, name in zip(infos, joined['relative_file_paths'])]
    joined['message_count'] = sum(info['message_count'] for info in infos)
    counts = {}
    for info in infos:
        for topic in info['topics_with_message_count']:
            counts[topic['topic_metadata']['name']] = counts.get(
                topic['topic_metadata']['name'], 0) + topic['message_count']
    for topic in joined['topics_with_message_count']:
        topic['message_count'] = counts[topic['topic_metadata']['name']]
    (folder / 'metadata.yaml').write_text(yaml.safe_dump(
        {'rosbag2_bagfile_information': joined}))
    return folder, truths


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_split_bag_and_the_same_files_without_metadata(tmp_path, capsys, storage):
    folder, _ = split_bag(tmp_path, storage)
    contract = ('--contract', PUSH_CONTRACT)
    rc, out, err = run(capsys, folder, *contract, '-o', tmp_path / 'a.safetensors')
    assert rc == 0, err
    assert '4 episodes, 40 transitions' in out and '(rosbag2)' in out
    (folder / 'metadata.yaml').unlink()
    rc, out, err = run(capsys, folder, *contract, '-o', tmp_path / 'b.safetensors')
    assert rc == 0, err
    assert '4 episodes, 40 transitions' in out
    assert 'has no metadata.yaml; message counts come from the storage files themselves' in out
    first, second = (DemonstrationSet.load(tmp_path / f'{x}.safetensors') for x in 'ab')
    np.testing.assert_array_equal(first.observation, second.observation)
    np.testing.assert_array_equal(first.action, second.action)


def test_progress_bar_follows_reading_then_decoding(tmp_path):
    push_bag(tmp_path / 'bag', episodes=2, steps=10)
    shown = io.StringIO()
    with tqdm(total=None, file=shown, mininterval=0, disable=False) as bar:
        episodes, _ = import_bag(tmp_path / 'bag', load_contract(PUSH_CONTRACT), Report(),
                                 progress=bar)
        declared = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())[
            'rosbag2_bagfile_information']['message_count']
        assert bar.n == bar.total == declared
    assert len(episodes) == 2
    assert 'bag: reading: 100%' in shown.getvalue() and 'bag: decoding: 100%' in shown.getvalue()
