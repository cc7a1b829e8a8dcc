"""
Demonstration bags from sim_bridge.recorder: exact read-back in mcap and sqlite3, atomic writes.

The bundled bag (sim_bridge/bags/push_demos_mcap, 25 episodes, seed 0, start 1700000000 s) must
read back, import through the importer with the push contract, and hold the env's observations.
"""

from collections import Counter, defaultdict
import json
from pathlib import Path

from csil_ros.core.data import DemonstrationSet
from csil_ros.importer.cli import main as import_main
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_typestore, Stores
from sim_bridge import recorder, tasks
from sim_bridge.tasks import make_task, push
import yaml

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / 'sim_bridge' / 'bags' / 'push_demos_mcap'
CONTRACT = REPO / 'config' / 'contracts' / 'push.yaml'
START_NS = 1_700_000_000 * 10**9
PERIOD_NS = 50_000_000  # push: 20 Hz
EPISODES = 10
JAZZY = get_typestore(Stores.ROS2_JAZZY)
TYPES = {'/joint_states': 'sensor_msgs/msg/JointState',
         '/puck_pose': 'geometry_msgs/msg/PoseStamped',
         '/goal_point': 'geometry_msgs/msg/PointStamped',
         '/command': 'std_msgs/msg/Float64MultiArray', '/episode_event': 'std_msgs/msg/String'}


def _record(path, *extra):
    return recorder.main(['-o', str(path), '--task', 'push', '--episodes', str(EPISODES),
                          '--start-time', '1700000000', '--quiet', *extra])


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """Record the first 10 episodes of the bundled bag's run as mcap and as sqlite3."""
    folder = tmp_path_factory.mktemp('bags')
    paths = {'mcap': folder / 'demos_mcap', 'sqlite3': folder / 'demos_sqlite3'}
    for storage, path in paths.items():
        assert _record(path, '--storage', storage) == 0
    return paths


def _read(path):
    """
    Return [(topic, receive ns, canonical CDR, decoded message)] and {topic: type} (AnyReader).

    The canonical CDR is the decoded message serialised again by rosbags: rclpy's Fast-CDR
    leaves alignment padding uninitialised, so raw bytes of equal messages can differ.
    """
    with AnyReader([Path(path)]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        rows = []
        for connection, ns, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            rows.append((connection.topic, ns, bytes(JAZZY.serialize_cdr(
                msg, connection.msgtype)), msg))
    return rows, types


def _check_timeline(rows, episodes):
    """Check counts, stamps and event contents of a recorder bag of push episodes."""
    by_topic = defaultdict(list)
    for topic, ns, _, msg in rows:
        by_topic[topic].append((ns, msg))
    events = [json.loads(msg.data) for _, msg in by_topic['/episode_event']]
    ends = [e for e in events if e['event'] == 'end']
    assert [e['event'] for e in events] == ['start', 'end'] * episodes
    assert [e['episode'] for e in ends] == list(range(episodes))
    steps = [e['steps'] for e in ends]
    assert all(e['truncated'] and not e['terminated'] and isinstance(e['success'], bool)
               and isinstance(e['return'], float) for e in ends)
    counts = Counter(topic for topic, *_ in rows)
    assert counts == {'/episode_event': 2 * episodes, '/command': sum(steps),
                      '/joint_states': sum(steps) + episodes, '/puck_pose': sum(steps) + episodes,
                      '/goal_point': sum(steps) + episodes}
    # Observations every period, with one period for each reset; header stamp == receive time.
    ticks = np.concatenate([np.arange(n + 1) + sum(steps[:k]) + k for k, n in enumerate(steps)])
    for topic in ('/joint_states', '/puck_pose', '/goal_point'):
        times = np.array([ns for ns, _ in by_topic[topic]])
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                           for _, m in by_topic[topic]])
        np.testing.assert_array_equal(times, START_NS + ticks * PERIOD_NS)
        np.testing.assert_array_equal(stamps, times)
    command_ticks = np.concatenate([t[:-1] for t in np.split(ticks, np.cumsum(
        np.add(steps, 1))[:-1])])
    np.testing.assert_array_equal([ns for ns, _ in by_topic['/command']],
                                  START_NS + command_ticks * PERIOD_NS + recorder.LATENCY_NS)
    joints = by_topic['/joint_states'][0][1]
    assert list(joints.name) == push.JOINT_NAMES
    assert len(joints.position) == len(joints.velocity) == len(joints.effort) == 3
    assert all(m.header.frame_id == 'table' for _, m in by_topic['/puck_pose'])
    return steps


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_recorded_bag_reads_back_exactly(bags, storage):
    rows, types = _read(bags[storage])
    assert types == TYPES
    _check_timeline(rows, EPISODES)
    with Reader(bags[storage]) as reader:  # metadata.yaml declares what is in the file
        declared = {c.topic: c.msgcount for c in reader.connections}
    assert declared == Counter(topic for topic, *_ in rows)
    metadata = yaml.safe_load((bags[storage] / 'metadata.yaml').read_text())
    info = metadata['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == storage


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_layout_is_that_of_ros2_bag_record(bags, storage):
    bag = bags[storage]
    extension = {'mcap': 'mcap', 'sqlite3': 'db3'}[storage]
    assert sorted(p.name for p in bag.iterdir()) == sorted(
        ['metadata.yaml', f'{bag.name}_0.{extension}'])
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['relative_file_paths'] == [f'{bag.name}_0.{extension}']
    assert info['files'][0]['path'] == f'{bag.name}_0.{extension}'
    assert info['ros_distro'] == 'jazzy'


def test_mcap_and_sqlite3_hold_the_same_messages(bags):
    mcap, _ = _read(bags['mcap'])
    sqlite, _ = _read(bags['sqlite3'])
    key = [(topic, ns) for topic, ns, *_ in mcap]
    assert sorted(key) == sorted((topic, ns) for topic, ns, *_ in sqlite)
    assert sorted(r[:3] for r in mcap) == sorted(r[:3] for r in sqlite)


def test_bundled_bag_reads_back_and_starts_like_a_new_recording(bags):
    rows, types = _read(BUNDLED)
    assert types == TYPES
    assert _check_timeline(rows, 25) == [100] * 25
    # Same seed and start time: its first 10 episodes hold the 10-episode bag's messages.
    first = sorted(r[:3] for r in _read(bags['mcap'])[0])
    end = max(ns for _, ns, *_ in first)
    assert sorted(r[:3] for r in rows if r[1] <= end) == first
    size_kb = sum(f.stat().st_size for f in BUNDLED.iterdir()) / 1024
    assert size_kb < 600, f'the bundled bag grew to {size_kb:.0f} KB'


def test_bundled_bag_imports_with_the_env_observations(tmp_path):
    output = tmp_path / 'push.safetensors'
    assert import_main([str(BUNDLED), '--contract', str(CONTRACT), '-o', str(output),
                        '--quiet']) == 0
    data = DemonstrationSet.load(output)
    assert data.num_episodes == 25
    assert len(data.observation) == 2500
    first = data.episode_index == 0
    env = make_task('push')
    observation, _ = env.reset(seed=0)
    replayed = [observation]
    for action in data.action[first]:  # the imported actions drive the env again
        replayed.append(env.step(action)[0])
    imported = np.concatenate([data.observation[first], data.next_observation[first][-1:]])
    np.testing.assert_allclose(imported, np.array(replayed), atol=2e-5)


def test_existing_bag_is_not_replaced_without_force(tmp_path):
    target = tmp_path / 'bag'
    target.mkdir()
    (target / 'keep').write_text('x')
    assert _record(target) == 1
    assert (target / 'keep').read_text() == 'x'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bag']


def test_force_replaces_an_existing_bag(tmp_path):
    target = tmp_path / 'bag'
    assert _record(target, '--episodes', '1') == 0
    assert _record(target, '--episodes', '2', '--force') == 0
    rows, _ = _read(target)
    _check_timeline(rows, 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bag']


def test_crash_while_writing_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def failing_step(self, physical):
        calls.append(1)
        if len(calls) > 150:
            raise KeyboardInterrupt
        return original(self, physical)

    original = recorder.TaskRunner.step
    monkeypatch.setattr(recorder.TaskRunner, 'step', failing_step)
    assert _record(tmp_path / 'bag') == 130
    assert list(tmp_path.iterdir()) == []


def test_failed_read_back_leaves_nothing(tmp_path, monkeypatch, capsys):
    class ShortReader(Reader):
        def messages(self, *args, **kwargs):
            for index, row in enumerate(super().messages(*args, **kwargs)):
                if index % 100:  # as a reader that silently skips messages would
                    yield row

    monkeypatch.setattr(recorder, 'Reader', ShortReader)
    assert _record(tmp_path / 'bag', '--storage', 'sqlite3') == 1
    assert 'read-back check failed' in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_task_without_expert_fails_clearly(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(tasks, 'EXPERT_DIR', tmp_path / 'no_experts')
    assert recorder.main(['-o', str(tmp_path / 'bag'), '--task', 'hopper', '--quiet']) == 1
    assert 'no expert for task' in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_markov_style_records_its_own_demonstrator(tmp_path):
    """--expert-style markov: the bag's commands are the memoryless demonstrator's actions."""
    paths = {style: tmp_path / style for style in ('teleoperator', 'markov')}
    for style, path in paths.items():
        assert _record(path, '--episodes', '2', '--expert-style', style) == 0
    commands = {style: np.array([r[3].data for r in _read(path)[0] if r[0] == '/command'])
                for style, path in paths.items()}
    assert commands['markov'].shape == commands['teleoperator'].shape == (200, 3)
    assert not np.allclose(commands['markov'], commands['teleoperator'])
    # The markov bag's first episode, replayed through a markov expert with the recorder's
    # stream, gives its commands again (physical units: the command topic's).
    env = make_task('push')
    expert = tasks.make_expert('push', env, 'markov')
    expert.reset(tasks.expert_generator(0))
    observation, _ = env.reset(seed=0)
    for command in commands['markov'][:100]:
        action = expert.act(observation)
        np.testing.assert_allclose(env.action_bounds.from_unit(action), command, atol=1e-6)
        observation = env.step(action)[0]


def test_an_expert_style_other_tasks_lack_fails_clearly(tmp_path, capsys):
    assert recorder.main(['-o', str(tmp_path / 'bag'), '--task', 'hopper', '--expert-style',
                          'markov', '--quiet']) == 1
    assert "expert style 'markov' is push's" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
