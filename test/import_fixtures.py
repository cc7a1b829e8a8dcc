"""Builders for the contract and importer tests: bags written here, real bags copied (no tests)."""

import json
from pathlib import Path
import shutil
import stat

from geometry_msgs.msg import PointStamped, PoseStamped
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String

REAL_BAGS = Path(__file__).resolve().parents[2] / 'shared' / 'testdata' / 'bags'
REPO = Path(__file__).resolve().parents[1]
PUSH_CONTRACT = REPO / 'config' / 'contracts' / 'push.yaml'
JOINTS = ['shoulder_joint', 'elbow_joint', 'wrist_joint']
JAZZY = get_typestore(Stores.ROS2_JAZZY)
SECOND = 1_000_000_000


def real_bag(tmp_path, relative):
    """Copy a bag from the shared real-bag folder into tmp_path (writable); skip if absent."""
    if not REAL_BAGS.is_dir():
        pytest.skip(f'the real test bags are not here ({REAL_BAGS}); they live beside the '
                    f'repository in shared/testdata/bags')
    source = REAL_BAGS / relative
    target = tmp_path / source.name
    if source.is_dir():
        shutil.copytree(source, target)
        for path in [target, *target.iterdir()]:
            path.chmod(path.stat().st_mode | stat.S_IWUSR)
    else:
        shutil.copyfile(source, target)
    return target


class BagWriter:
    """rosbags' Writer fed with raw CDR bytes (from rclpy's serialize_message)."""

    def __init__(self, path, storage='mcap', compression=None):
        self.writer = Writer(path, version=9, storage_plugin=(
            StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3))
        if compression:
            self.writer.set_compression(getattr(CompressionMode, compression.upper()),
                                        CompressionFormat.ZSTD)
        self.writer.open()
        self.connections = {}
        self.pending = []

    def add(self, topic, msgtype, stamp_ns, message):
        """Queue an rclpy message (or raw bytes) for `topic` at receive time stamp_ns."""
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=JAZZY)
        data = message if isinstance(message, bytes) else serialize_message(message)
        self.pending.append((int(stamp_ns), len(self.pending), topic, data))

    def close(self):
        """Write everything in time order (as a recorder would) and finish the bag."""
        for stamp, _, topic, data in sorted(self.pending):
            self.writer.write(self.connections[topic], stamp, data)
        self.writer.close()


def joint_state(stamp_ns, position, velocity, order=(0, 1, 2)):
    """Return an rclpy JointState naming the joints in `order`, with a header stamp."""
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), SECOND)
    msg.name = [JOINTS[i] for i in order]
    msg.position = [float(position[i]) for i in order]
    msg.velocity = [float(velocity[i]) for i in order]
    return msg


def pose(x, y):
    msg = PoseStamped()
    msg.pose.position.x, msg.pose.position.y = float(x), float(y)
    msg.pose.orientation.w = 1.0
    return msg


def point(x, y):
    msg = PointStamped()
    msg.point.x, msg.point.y = float(x), float(y)
    return msg


def command(values):
    msg = Float64MultiArray()
    msg.data = [float(v) for v in values]
    return msg


def event(name, episode, **fields):
    msg = String()
    msg.data = json.dumps({'event': name, 'episode': episode, **fields})
    return msg


def push_bag(path, episodes=3, steps=20, storage='mcap', compression=None, seed=0,
             joint_hz=100.0, jitter_s=0.002, terminated=(), nan_in=(), skip_commands_in=(),
             joint_gap_in=(), extra=(), start_s=1000):
    """
    Write a bag with the push bridge's topics at irregular rates; return the ground truth.

    joint_states run at joint_hz (names in a rotating order), puck_pose at 20 Hz, goal_point at
    2 Hz, commands at 20 Hz, each with uniform jitter; an episode_event start/end brackets each
    episode. The truth holds every message as (time, rclpy message) per topic and the episode
    spans, so tests can recompute what the importer should produce. `extra` holds further
    (topic, type, time, message or raw bytes) to write.
    """
    rng = np.random.default_rng(seed)
    bag = BagWriter(path, storage, compression)
    truth = {'joint_states': [], 'puck_pose': [], 'goal_point': [], 'command': [],
             'episodes': []}
    clock = start_s * SECOND

    def jitter():
        return int(rng.uniform(-jitter_s, jitter_s) * SECOND)

    for number in range(episodes):
        start = clock
        end = start + int((steps + 1) / 20.0 * SECOND)
        bag.add('/episode_event', 'std_msgs/msg/String', start, event('start', number))
        t, k = start + SECOND // 200, 0
        while t < end:
            if not (number in joint_gap_in and start + SECOND // 4 < t < start + SECOND // 2):
                q = rng.normal(size=3)
                v = np.nan if number in nan_in and 5 <= k < 15 else rng.normal()
                msg = joint_state(t, q, [v, 0.5, -0.5], order=np.roll([0, 1, 2], k % 3))
                bag.add('/joint_states', 'sensor_msgs/msg/JointState', t, msg)
                truth['joint_states'].append((t, msg))
            t, k = t + int(SECOND / joint_hz) + jitter(), k + 1
        for i in range(steps + 1):
            t = start + int((i + 0.3) / 20.0 * SECOND) + jitter()
            msg = pose(*rng.uniform(0.3, 0.4, 2))
            bag.add('/puck_pose', 'geometry_msgs/msg/PoseStamped', t, msg)
            truth['puck_pose'].append((t, msg))
        for i in range(0, steps + 1, 10):
            t = start + int(i / 20.0 * SECOND) + SECOND // 100
            msg = point(*rng.uniform(0.3, 0.5, 2))
            bag.add('/goal_point', 'geometry_msgs/msg/PointStamped', t, msg)
            truth['goal_point'].append((t, msg))
        if number not in skip_commands_in:
            for i in range(steps):
                t = start + int((i + 0.6) / 20.0 * SECOND) + jitter()
                msg = command(rng.uniform(-2.5, 2.5, 3))
                bag.add('/command', 'std_msgs/msg/Float64MultiArray', t, msg)
                truth['command'].append((t, msg))
        done = number in terminated
        bag.add('/episode_event', 'std_msgs/msg/String', end,
                event('end', number, terminated=done, truncated=not done, steps=steps))
        truth['episodes'].append((start, end, done))
        clock = end + SECOND
    for item in extra:
        bag.add(*item)
    bag.close()
    return truth
