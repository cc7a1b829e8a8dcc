"""
`ros2 run csil_ros record_demos` / `csil-ros record-demos`: expert demonstrations as a rosbag2 bag.

    record_demos --task push --episodes 25 --seed 0 -o sim_bridge/bags/push_demos_mcap

Rolls out the task's expert (``make_expert``) and writes what the live bridge would publish, as
``ros2 bag record`` of it would store it: the same topics and types (sim_bridge.messages builds
the very rclpy messages the node publishes, serialised with rclpy's serialize_message), the
node's offered QoS as discovery reports it, header stamps equal to receive times, and the
bridge's timeline at the task's control period: episode k's start event and first observation
at its first tick, each command LATENCY_NS after the observation it answers, the next
observation one period later, the end event with the last observation, and one period for the
reset before the next episode (as the realtime bridge takes one tick to announce it).

Storage: mcap (default, zstd chunk compression unless --compression none) or sqlite3. The bag is
written into a temporary folder beside the target, read back (message count per topic must equal
what was written: rosbags can read zero messages without an error), and only then renamed into
place, so a crash or an error leaves no bag, never a partial one. Exit status: 0, 1 on error
(with a one-line reason), 2 for a bad command line, 130 when interrupted.
"""

import argparse
from collections import Counter
import os
from pathlib import Path
import shutil
import sys
import tempfile
import time

from rclpy.serialization import serialize_message
from rosbags.rosbag2 import (CompressionFormat, CompressionMode, Reader, ReaderError,
                             StoragePlugin, Writer, WriterError)
from rosbags.typesys import get_typestore, Stores
from sim_bridge.messages import (COMMAND, command_message, EVENT, event_message, QOS,
                                 recorded_qos, StateMessages)
from sim_bridge.runner import TaskRunner
from sim_bridge.tasks import (DEFAULT_TASK, expert_generator, EXPERT_STYLES, make_expert,
                              TASK_NAMES)
from tqdm import tqdm

LATENCY_NS = 1_000_000  # a command follows the observation it answers by 1 ms
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}


class RecordError(Exception):
    """The bag could not be written completely; the text says why."""


def build_parser():
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='record_demos', description='Roll out a task expert and write a rosbag2 bag with '
        'the topics, stamps and rates of the live sim_bridge node.')
    parser.add_argument('--task', default=DEFAULT_TASK, choices=TASK_NAMES,
                        help=f'task (default {DEFAULT_TASK}); it needs an expert')
    parser.add_argument('--episodes', type=int, default=25, help='episodes (default 25)')
    parser.add_argument('--seed', type=int, default=0,
                        help='seed of the task and the expert (default 0)')
    parser.add_argument('--output', '-o', required=True, help='bag folder to create')
    parser.add_argument('--storage', choices=sorted(STORAGES), default='mcap',
                        help='storage format (default mcap)')
    parser.add_argument('--compression', choices=('zstd', 'none'), default='zstd',
                        help='mcap chunk compression (default zstd; sqlite3: none)')
    parser.add_argument('--start-time', type=float, default=None, metavar='SECONDS',
                        help='stamp of the first message, seconds since the epoch '
                             '(default: now)')
    parser.add_argument('--expert-style', choices=sorted(EXPERT_STYLES), default='teleoperator',
                        help="push's demonstrator: 'teleoperator' (the bundled bags') or "
                        "'markov' (acts on the observation alone; sim_bridge/tasks/README.md)")
    parser.add_argument('--force', action='store_true', help='replace an existing bag')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    return parser


def record(path, task, episodes, seed, storage='mcap', compression='zstd', start_ns=None,
           progress=True, expert_style='teleoperator'):
    """
    Write ``episodes`` expert episodes into a new bag folder ``path``.

    Returns (messages written per topic name, episode end events). Raises RecordError,
    ValueError (no expert for the task) or rosbags' WriterError.
    """
    runner = TaskRunner(task, seed)
    expert = make_expert(task, runner.env, expert_style)
    expert_rng = expert_generator(seed)
    bounds = runner.env.action_bounds
    states = StateMessages(runner.env)
    period_ns = int(round(1e9 / runner.env.control_rate_hz))
    start_ns = time.time_ns() if start_ns is None else int(start_ns)

    writer = Writer(path, version=9, storage_plugin=STORAGES[storage])
    if storage == 'mcap' and compression == 'zstd':
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    store = get_typestore(Stores.ROS2_JAZZY)
    counts, ends = Counter(), []
    try:
        connections = {
            topic.name: writer.add_connection('/' + topic.name, topic.msgtype, typestore=store,
                                              offered_qos_profiles=recorded_qos(QOS))
            for topic in [*states.topics, COMMAND, EVENT]}

        def write(topic, ns, msg):
            writer.write(connections[topic.name], ns, serialize_message(msg))
            counts[topic.name] += 1

        def write_state(ns):
            for topic, msg in states.messages(runner.robot_state(), ns):
                write(topic, ns, msg)

        tick = 0
        for _ in tqdm(range(episodes), unit='episode', desc=f'{task} demos', leave=False,
                      disable=None if progress else True, file=sys.stderr):
            runner.reset()
            expert.reset(expert_rng)
            write(EVENT, start_ns + tick * period_ns, event_message(
                runner.episode.start_event()))
            write_state(start_ns + tick * period_ns)
            ended = False
            while not ended:
                physical = bounds.from_unit(expert.act(runner.observation))
                ns = start_ns + tick * period_ns
                write(COMMAND, ns + LATENCY_NS, command_message(physical, runner.joint_label))
                applied, reason = runner.check(physical)
                if applied is None:
                    raise RecordError(f'the expert produced a command the bridge refuses: '
                                      f'{reason}')
                ended = runner.step(applied)
                tick += 1
                write_state(start_ns + tick * period_ns)
            ends.append(runner.episode.end_event())
            write(EVENT, start_ns + tick * period_ns, event_message(ends[-1]))
            tick += 1  # the reset takes one control period, as in the realtime bridge
        writer.close()
    except BaseException:
        writer.abort()
        raise
    return dict(counts), ends


def verify(path, written):
    """Read the bag back; raise RecordError unless every topic has exactly what was written."""
    try:
        with Reader(path) as reader:
            declared = {c.topic.lstrip('/'): c.msgcount for c in reader.connections}
            found = Counter(c.topic.lstrip('/') for c, _, _ in reader.messages())
    except ReaderError as err:
        raise RecordError(f'the bag written to {path} does not read back: {err}') from None
    for topic, count in written.items():
        if declared.get(topic) != count or found.get(topic, 0) != count:
            raise RecordError(f'read-back check failed for {path}: {topic} has {count} messages '
                              f'written, {declared.get(topic)} declared, '
                              f'{found.get(topic, 0)} read back')


def name_like_ros2_bag_record(bag: Path) -> None:
    """
    Give the written bag the layout `ros2 bag record` leaves: `<name>_0.<ext>`, distro jazzy.

    rosbags names the single storage file `<name>.<ext>` and writes `ros_distro: rosbags`;
    rosbag2 numbers its split files from `_0` and records the distro it ran on.
    """
    metadata = bag / 'metadata.yaml'
    text = metadata.read_text()
    for storage in bag.iterdir():
        if storage.name != 'metadata.yaml':
            numbered = f'{storage.stem}_0{storage.suffix}'
            storage.rename(bag / numbered)
            text = text.replace(f' {storage.name}\n', f' {numbered}\n')
    metadata.write_text(text.replace('ros_distro: rosbags\n', 'ros_distro: jazzy\n'))


def _size_kb(path):
    return sum(f.stat().st_size for f in Path(path).iterdir()) / 1024


def main(argv=None):
    """Record the bag; return the exit status."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # argparse printed the usage error or the help
        return exit_.code
    target = Path(args.output)
    scratch = None
    try:
        if args.episodes < 1:
            raise RecordError(f'--episodes must be at least 1, got {args.episodes}')
        if os.path.lexists(target) and not args.force:
            raise RecordError(f'{target} exists; pass --force to replace it')
        if not target.parent.is_dir():
            raise RecordError(f'the folder of --output, {target.parent}, does not exist')
        # The bag is written under its final name inside a scratch folder beside the target
        # (same file system, so the rename is atomic; rosbags names the storage file after it).
        scratch = Path(tempfile.mkdtemp(prefix=f'.{target.name}.', suffix='.partial',
                                        dir=target.parent))
        bag = scratch / target.name
        start_ns = None if args.start_time is None else round(args.start_time * 1e9)
        counts, ends = record(bag, args.task, args.episodes, args.seed, args.storage,
                              args.compression, start_ns, progress=not args.quiet,
                              expert_style=args.expert_style)
        name_like_ros2_bag_record(bag)
        verify(bag, counts)
        if os.path.lexists(target):
            os.rename(target, scratch / 'replaced')
        os.rename(bag, target)
    except (RecordError, ValueError, WriterError) as err:
        print(f'record_demos: error: {err}; no bag was written', file=sys.stderr)
        return 1
    except OSError as err:
        print(f'record_demos: error: {err.strerror or err} ({err.filename or target}); no bag '
              f'was written', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('record_demos: interrupted; no bag was written', file=sys.stderr)
        return 130
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    success = [e['success'] for e in ends if e['success'] is not None]
    outcome = f', expert success {sum(success)}/{len(success)}' if success else ''
    print(f'wrote {target} ({args.storage}, {_size_kb(target):.0f} KB): {len(ends)} episodes, '
          f'{sum(e["steps"] for e in ends)} steps{outcome}; messages: '
          + ', '.join(f'/{topic} {count}' for topic, count in counts.items()))
    return 0


if __name__ == '__main__':
    sys.exit(main())
