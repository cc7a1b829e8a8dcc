"""
`csil-ros bench import`: the rosbag importer's messages per second against plain rosbags.

A bag of push's topics is generated in a temporary folder: joint states at a high
rate (500 Hz by default) plus 20 Hz commands, puck and goal poses and episode events, about
108k messages. Timed on that same bag, in the same run, best of --repeats:
  - the importer: read, decode, vectorise through the push contract, split and align episodes,
    build and save the demonstration set;
  - rosbags' own loop: AnyReader.messages() with AnyReader.deserialize() on every message.
ratio = import_msgs_per_s / rosbags_msgs_per_s (the target is >= 0.7).
"""

import argparse
import json
from pathlib import Path
import tempfile
import time

from csil_ros.contract.schema import load_contract
from csil_ros.importer.cli import import_demonstrations
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

PUSH_CONTRACT = Path(__file__).resolve().parents[2] / 'config' / 'contracts' / 'push.yaml'
JOINTS = ['shoulder_joint', 'elbow_joint', 'wrist_joint']
SECOND = 1_000_000_000


def _stamped(store, kind, stamp, **fields):
    time_ = store.types['builtin_interfaces/msg/Time'](*divmod(stamp, SECOND))
    header = store.types['std_msgs/msg/Header'](time_, 'world')
    return store.types[kind](header, **fields)


def write_bag(path, seconds, joint_hz, storage='mcap', seed=0):
    """Write a push-task recording of `seconds` (5 s episodes); return its message count."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    rng = np.random.default_rng(seed)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    messages = []
    for episode in range(int(seconds // 5)):
        start = (100 + 5 * episode) * SECOND
        event = types['std_msgs/msg/String']
        messages.append((start, '/episode_event', event(json.dumps(
            {'event': 'start', 'episode': episode}))))
        for t in start + 1_000_000 + np.arange(int(4.98 * joint_hz)) * int(SECOND / joint_hz):
            q = rng.normal(size=3)
            messages.append((int(t), '/joint_states', _stamped(
                store, 'sensor_msgs/msg/JointState', int(t), name=JOINTS, position=q,
                velocity=q * 0.5, effort=q * 0.1)))
        for step in range(99):
            t = start + 2_000_000 + step * SECOND // 20
            pose = types['geometry_msgs/msg/Pose'](
                types['geometry_msgs/msg/Point'](*rng.uniform(0.3, 0.4, 2), 0.02),
                types['geometry_msgs/msg/Quaternion'](0.0, 0.0, 0.0, 1.0))
            messages.append((t, '/puck_pose', _stamped(store, 'geometry_msgs/msg/PoseStamped', t,
                                                       pose=pose)))
            if step % 10 == 0:
                messages.append((t, '/goal_point', _stamped(
                    store, 'geometry_msgs/msg/PointStamped', t,
                    point=types['geometry_msgs/msg/Point'](0.4, 0.1, 0.0))))
            messages.append((t + 3_000_000, '/command', types['std_msgs/msg/Float64MultiArray'](
                types['std_msgs/msg/MultiArrayLayout']([], 0), rng.uniform(-2, 2, 3))))
        messages.append((start + int(4.99 * SECOND), '/episode_event', event(json.dumps(
            {'event': 'end', 'episode': episode, 'terminated': False, 'truncated': True}))))
    kinds = {'/episode_event': 'std_msgs/msg/String',
             '/joint_states': 'sensor_msgs/msg/JointState',
             '/puck_pose': 'geometry_msgs/msg/PoseStamped',
             '/goal_point': 'geometry_msgs/msg/PointStamped',
             '/command': 'std_msgs/msg/Float64MultiArray'}
    messages.sort(key=lambda item: item[0])
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        connections = {topic: writer.add_connection(topic, kind, typestore=store)
                       for topic, kind in kinds.items()}
        for stamp, topic, msg in messages:
            writer.write(connections[topic], stamp, store.serialize_cdr(msg, kinds[topic]))
    return len(messages)


def _rosbags_loop(bag):
    count = 0
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            count += 1
    return count


def _import(bag, contract, output):
    data, _, _ = import_demonstrations([bag], contract, progress=False)
    data.save(output)
    return data


def run(seconds, joint_hz, storage, repeats):
    """Generate the bag, time both loops on it, return the report."""
    contract = load_contract(PUSH_CONTRACT)
    with tempfile.TemporaryDirectory(prefix='csil_ros_bench_import_') as folder:
        bag = Path(folder) / 'bag'
        messages = write_bag(bag, seconds, joint_hz, storage)
        best_import = best_rosbags = float('inf')
        for _ in range(repeats):
            start = time.perf_counter()
            data = _import(bag, contract, Path(folder) / 'demos.safetensors')
            best_import = min(best_import, time.perf_counter() - start)
            start = time.perf_counter()
            decoded = _rosbags_loop(bag)
            best_rosbags = min(best_rosbags, time.perf_counter() - start)
        if decoded != messages:
            raise RuntimeError(f'rosbags decoded {decoded} of {messages} messages')
    return {
        'messages': messages, 'storage': storage, 'joint_hz': joint_hz,
        'episodes': int(data.num_episodes), 'transitions': int(len(data.observation)),
        'import_s': best_import, 'rosbags_s': best_rosbags,
        'import_msgs_per_s': messages / best_import, 'rosbags_msgs_per_s': messages / best_rosbags,
        'ratio': best_rosbags / best_import, 'repeats': repeats}


def main(argv=None) -> int:
    """Entry point of `csil-ros bench import`."""
    parser = argparse.ArgumentParser(prog='csil-ros bench import', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--seconds', type=float, default=200.0,
                        help='recording length (5 s episodes); 200 s gives ~108k messages')
    parser.add_argument('--joint-hz', type=float, default=500.0, help='joint state rate')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    parser.add_argument('--repeats', type=int, default=3, help='timings per side (best kept)')
    parser.add_argument('--json', action='store_true', help='JSON object as the last line')
    args = parser.parse_args(argv)
    report = run(args.seconds, args.joint_hz, args.storage, args.repeats)
    print(f'bag: {report["messages"]} messages ({args.storage}, joint states at '
          f'{args.joint_hz:g} Hz, commands at 20 Hz)')
    print(f'importer: {report["import_msgs_per_s"]:,.0f} msg/s ({report["import_s"]:.2f} s, '
          f'{report["episodes"]} episodes, {report["transitions"]} transitions)')
    print(f'rosbags read + deserialize: {report["rosbags_msgs_per_s"]:,.0f} msg/s '
          f'({report["rosbags_s"]:.2f} s)')
    print(f'ratio: {report["ratio"]:.2f} (target >= 0.7)')
    if args.json:
        print(json.dumps(report))
    return 0
