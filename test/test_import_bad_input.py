"""Bad input gets one clear message and a non-zero exit; nothing is lost without a report."""

from pathlib import Path

from csil_ros.core.data import DemonstrationSet
from csil_ros.importer.cli import main
from import_fixtures import BagWriter, command, JAZZY, joint_state, point, pose, PUSH_CONTRACT
from import_fixtures import push_bag, SECOND
import pytest
from rosbags.highlevel import AnyReader
import yaml


def run(capsys, *args):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert 'Traceback' not in out + err
    return rc, out, err


def run_push(capsys, tmp_path, bag, *extra):
    return run(capsys, bag, '--contract', PUSH_CONTRACT, '-o', tmp_path / 'out.safetensors',
               *extra)


def test_missing_topic_lists_what_the_bag_has(tmp_path, capsys):
    bag = BagWriter(tmp_path / 'bag')
    bag.add('/joint_states', 'sensor_msgs/msg/JointState', SECOND,
            joint_state(0, [0] * 3, [0] * 3))
    bag.add('/puck_pose', 'geometry_msgs/msg/PoseStamped', SECOND, pose(0, 0))
    bag.add('/cmd_vel', 'std_msgs/msg/Float64MultiArray', SECOND, command([0, 0, 0]))
    bag.close()
    rc, out, err = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 1 and out == ''
    assert err.startswith('import_demos: error: ')
    assert ('the contract reads /goal_point (geometry_msgs/msg/PointStamped) for observation '
            'goal, but the bag has no such topic. The bag has: /cmd_vel '
            '(std_msgs/msg/Float64MultiArray, 1 messages); /joint_states '
            '(sensor_msgs/msg/JointState, 1 messages); /puck_pose '
            '(geometry_msgs/msg/PoseStamped, 1 messages)') in err
    assert not (tmp_path / 'out.safetensors').exists()


def test_type_mismatch_names_both_types(tmp_path, capsys):
    bag = BagWriter(tmp_path / 'bag')
    for topic, msgtype, msg in [
            ('/joint_states', 'sensor_msgs/msg/JointState', joint_state(0, [0] * 3, [0] * 3)),
            ('/puck_pose', 'geometry_msgs/msg/PointStamped', point(0, 0)),
            ('/goal_point', 'geometry_msgs/msg/PointStamped', point(0, 0)),
            ('/command', 'std_msgs/msg/Float64MultiArray', command([0, 0, 0]))]:
        bag.add(topic, msgtype, SECOND, msg)
    bag.close()
    rc, _, err = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 1
    assert ('topic /puck_pose has type geometry_msgs/msg/PointStamped in the bag, but the '
            'contract expects geometry_msgs/msg/PoseStamped (for observation puck)') in err


def test_empty_bag_is_refused(tmp_path, capsys):
    writer = BagWriter(tmp_path / 'empty', storage='sqlite3')
    writer.connections['/command'] = writer.writer.add_connection(
        '/command', 'std_msgs/msg/Float64MultiArray', typestore=JAZZY)
    writer.close()
    rc, _, err = run_push(capsys, tmp_path, tmp_path / 'empty')
    assert rc == 1
    assert ('empty is an empty bag: it declares no messages (topics: /command '
            '(std_msgs/msg/Float64MultiArray, 0 messages))') in err


def test_episode_without_actions_is_reported_and_the_others_kept(tmp_path, capsys):
    push_bag(tmp_path / 'bag', episodes=3, steps=10, skip_commands_in=(1,))
    rc, out, _ = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 0 and '2 episodes, 20 transitions' in out
    assert ('episode 1 (start 1001.550 s) (0 steps) rejected: it has no action messages on '
            '/command') in out
    report = DemonstrationSet.load(tmp_path / 'out.safetensors').metadata['drop_report']
    assert report['rejected_episodes'] == [{
        'bag': str(tmp_path / 'bag'), 'episode': 'episode 1 (start 1001.550 s)', 'steps': 0,
        'reason': 'it has no action messages on /command'}]


def test_nothing_importable_is_a_failure_with_every_reason(tmp_path, capsys):
    push_bag(tmp_path / 'bag', episodes=2, steps=10)
    raw = yaml.safe_load(PUSH_CONTRACT.read_text())
    raw['episodes']['min_steps'] = 50
    contract = tmp_path / 'long.yaml'
    contract.write_text(yaml.safe_dump(raw))
    rc, out, err = run(capsys, tmp_path / 'bag', '--contract', contract, '-o',
                       tmp_path / 'out.safetensors')
    assert rc == 1 and out == ''
    assert 'no episode could be imported from 1 bag(s):' in err
    assert err.count('rejected: only 10 usable steps (min_steps is 50)') == 2
    assert not (tmp_path / 'out.safetensors').exists()


def test_nan_rejects_only_its_episode_and_names_the_dimension(tmp_path, capsys):
    push_bag(tmp_path / 'bag', episodes=3, steps=10, nan_in=(2,))
    rc, out, _ = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 0 and '2 episodes, 20 transitions' in out
    assert ('episode 2 (start 1003.100 s) (10 steps) rejected: a NaN or inf value in '
            'joint_velocity/velocity.shoulder_joint at') in out


def test_metadata_declaring_more_than_the_storage_holds_fails_loudly(tmp_path, capsys):
    push_bag(tmp_path / 'bag', episodes=2, steps=10)
    metadata = tmp_path / 'bag' / 'metadata.yaml'
    info = yaml.safe_load(metadata.read_text())
    for topic in info['rosbag2_bagfile_information']['topics_with_message_count']:
        if topic['topic_metadata']['name'] == '/command':
            topic['message_count'] += 1
    metadata.write_text(yaml.safe_dump(info))
    rc, _, err = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 1
    assert ('decoded 20 of the 21 messages metadata.yaml declares for /command; the storage is '
            'truncated or its index is wrong') in err


def test_qos_text_mismatch_is_the_silent_zero_and_is_recovered(tmp_path, capsys):
    push_bag(tmp_path / 'bag', episodes=2, steps=10)
    metadata = tmp_path / 'bag' / 'metadata.yaml'
    info = yaml.safe_load(metadata.read_text())
    profile = ('- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline:\n'
               '    sec: 0\n    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n'
               '  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n'
               '  avoid_ros_namespace_conventions: false')
    for topic in info['rosbag2_bagfile_information']['topics_with_message_count']:
        topic['topic_metadata']['offered_qos_profiles'] = profile
    metadata.write_text(yaml.safe_dump(info))
    with AnyReader([tmp_path / 'bag']) as reader:  # the trap: no error, no messages
        assert reader.message_count > 0 and sum(1 for _ in reader.messages()) == 0
    rc, out, _ = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 0 and '2 episodes, 20 transitions' in out
    assert ("metadata.yaml and the storage file disagree on the QoS of /command; rosbags' "
            'folder reader yields 0 messages for such a topic') in out


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_damaged_storage_fails_naming_the_file_or_salvages_intact_episodes(tmp_path, capsys,
                                                                           storage):
    push_bag(tmp_path / 'bag', episodes=8, steps=40, joint_hz=1000, storage=storage)
    path = next(p for p in (tmp_path / 'bag').iterdir() if p.suffix in ('.mcap', '.db3'))
    data = path.read_bytes()
    if storage == 'mcap':
        path.write_bytes(data[:len(data) * 55 // 100])  # cut off, as by a full disk
    else:
        middle = len(data) // 2 // 4096 * 4096
        path.write_bytes(data[:middle] + bytes(4096) + data[middle + 4096:])  # a zeroed page
    rc, _, err = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 1
    assert f'storage file {path} is damaged (' in err
    assert 're-run with --salvage to import the episodes that are intact' in err
    rc, out, err = run_push(capsys, tmp_path, tmp_path / 'bag', '--salvage')
    assert rc == 0, err
    data = DemonstrationSet.load(tmp_path / 'out.safetensors')
    assert 1 <= data.num_episodes < 8 and len(data.observation) == 40 * data.num_episodes
    assert f'damaged: {path}: ' in out
    assert 'data lost to damage in ' in out and 'messages not recovered: /joint_states ' in out
    assert 'rejected: it overlaps data lost to damage' in out
    assert data.metadata['drop_report']['damage']


def test_unsupported_serialization_of_a_topic_is_refused(tmp_path, capsys):
    push_bag(tmp_path / 'bag', episodes=1, steps=5)
    metadata = tmp_path / 'bag' / 'metadata.yaml'
    info = yaml.safe_load(metadata.read_text())
    for topic in info['rosbag2_bagfile_information']['topics_with_message_count']:
        if topic['topic_metadata']['name'] == '/command':
            topic['topic_metadata']['serialization_format'] = 'msgpack'
    metadata.write_text(yaml.safe_dump(info))
    rc, _, err = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 1
    assert ("topic /command uses serialization format 'msgpack'; only CDR (ROS 2) and ROS 1 "
            'bags can be read') in err


def test_undecodable_message_names_topic_and_time(tmp_path, capsys):
    push_bag(tmp_path / 'garbled', episodes=1, steps=5, extra=[
        ('/joint_states', 'sensor_msgs/msg/JointState', 1000 * SECOND + 7,
         b'\x00\x01\x00\x00junk')])
    rc, _, err = run_push(capsys, tmp_path, tmp_path / 'garbled')
    assert rc == 1
    assert ('a message on /joint_states at 1000.000 s does not decode as '
            'sensor_msgs/msg/JointState') in err


@pytest.mark.parametrize('args, expected', [
    (['/no/such/bag'], 'no such bag: /no/such/bag'),
    (['--contract', '/no/such/contract.yaml'], 'cannot read contract /no/such/contract.yaml'),
    (['-o', 'demos.npz'], '--output must end in .safetensors, got'),
    (['-o', '/no/such/folder/demos.safetensors'], 'the folder of --output, /no/such/folder, '
                                                  'does not exist'),
])
def test_command_line_mistakes(tmp_path, capsys, args, expected):
    push_bag(tmp_path / 'bag', episodes=1, steps=5)
    argv = {'bag': str(tmp_path / 'bag'), '--contract': str(PUSH_CONTRACT),
            '-o': str(tmp_path / 'out.safetensors')}
    if args[0].startswith('-'):
        argv[args[0]] = args[1]
    else:
        argv['bag'] = args[0]
    rc, _, err = run(capsys, argv.pop('bag'), *[x for pair in argv.items() for x in pair])
    assert rc == 1 and expected in err


def test_usage_errors_exit_2_and_existing_output_needs_force(tmp_path, capsys):
    rc, _, err = run(capsys, 'some_bag', '-o', 'x.safetensors')
    assert rc == 2 and 'the following arguments are required: --contract' in err
    push_bag(tmp_path / 'bag', episodes=1, steps=5)
    output = tmp_path / 'out.safetensors'
    output.write_bytes(b'keep me')
    rc, _, err = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 1 and 'exists; pass --force to overwrite it' in err
    assert output.read_bytes() == b'keep me'
    assert run_push(capsys, tmp_path, tmp_path / 'bag', '--force')[0] == 0
    assert DemonstrationSet.load(output).num_episodes == 1
    assert not Path(str(output) + '.partial').exists()


def test_a_command_of_the_wrong_length_or_with_inf_rejects_only_its_episode(tmp_path, capsys):
    spans = push_bag(tmp_path / 'probe', episodes=3, steps=10)['episodes']
    middle = [start + (end - start) // 2 + 7 for start, end, _ in spans]
    push_bag(tmp_path / 'bag', episodes=3, steps=10, extra=[
        ('/command', 'std_msgs/msg/Float64MultiArray', middle[1], command([1.0, 2.0])),
        ('/command', 'std_msgs/msg/Float64MultiArray', middle[2],
         command([float('inf'), 0.0, 0.0]))])
    rc, out, _ = run_push(capsys, tmp_path, tmp_path / 'bag')
    assert rc == 0 and '1 episodes, 10 transitions' in out
    assert ('episode 1 (start 1001.550 s) (11 steps) rejected: a message that could not be read '
            '(action (/command, std_msgs/msg/Float64MultiArray): data has 2 values, the contract '
            'reads data[0]..data[2])') in out
    assert 'episode 2 (start 1003.100 s) (11 steps) rejected: a NaN or inf value in action' in out
