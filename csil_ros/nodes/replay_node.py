"""
The replay node: demonstrations for the learners, and every online transition, stored durably.

    ros2 run csil_ros replay --ros-args -p store_dir:=runs/replay -p demonstrations:=d.safetensors

At start it loads the demonstration set (a .safetensors file, or rosbags imported through a
contract) and publishes it latched on /csil/replay/demonstrations. Transitions from the policy
nodes (/csil/transitions) are checked (layout, finite values, robot and seq ids, duplicates per
robot; a row resent into a gap of its robot's seqs is kept), appended to the append-only store
in ``store_dir`` (csil_ros/store) and streamed with their replay_seq on /csil/replay/stream. A
learner that asks on /csil/replay/request gets every stored row after the replay_seq it names,
in batches sent from a timer, so a long history never holds up ingestion. A restart on the same
store_dir keeps the numbering and serves the old history. /csil/replay/status (JSON) and
/diagnostics report the counts; the status also tells the policy nodes what is stored (per
robot: the last seq and the missing ones) and which process this is (`instance`, new at every
start), so that they resend what a dead replay node never stored (csil_ros/nodes/outbox.py).
SIGINT or SIGTERM closes the store (fsync) and exits 0. Topics and layouts:
csil_ros/nodes/README.md.
"""

import argparse
import sys
import time
import uuid

from csil_ros.contract.schema import ContractError, load_contract
from csil_ros.contract.vectorize import compile_contract
from csil_ros.core.data import DemonstrationSet
from csil_ros.importer.cli import import_demonstrations, ImportFailed
from csil_ros.importer.reader import BagError
from csil_ros.nodes import messages
from csil_ros.nodes.parameters import declare, descriptor, help_text
from csil_ros.nodes.paths import config_file, data_path, package_roots
from csil_ros.nodes.startup import (construct, dump_stacks_on_sigusr1, spin_until_stopped,
                                    StopSignals)
from csil_ros.store import StoreCorruption, StoreError, TransitionStore, valid_ids
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray

NODE_NAME = 'replay'
MISSING_RANGES_SHOWN = 16  # per robot in the status; the last one shown reaches the last missing
# name -> (default, description with unit, (low, high) or None, read-only)
PARAMETERS = {
    'store_dir': ('', 'folder of the durable transition store (created if absent; required). A '
                  'restart on the same folder keeps the replay_seq numbering and the history',
                  None, True),
    'demonstrations': ('', 'path of a demonstration set .safetensors (csil-ros import-demos or '
                       "DemonstrationSet.save); '' = none", None, True),
    'bags': ([], 'rosbag paths imported through `contract` at start, instead of '
             '`demonstrations`; [] = none', None, True),
    'contract': ('', 'interface contract: a name in config/contracts (push) or a YAML path; '
                 'gives obs_dim and action_dim, and is required with `bags`', None, True),
    'demo_episodes': (0, 'episodes: publish only the first N episodes of the demonstrations; '
                      '0 = all', (0, 1_000_000), True),
    'stream_batch_rows': (1024, 'rows: most rows per /csil/replay/stream message',
                          (1, messages.MAX_ROWS), True),
    'serve_period_s': (0.01, 's, period of the timer that answers /csil/replay/request: one '
                       'batch per asking learner per tick', (0.001, 1.0), True),
    'status_period_s': (1.0, 's, period of /csil/replay/status and /diagnostics',
                        (0.05, 60.0), True),
    'fsync_every_records': (1000, 'records: fsync the store once this many are unsynced; '
                            '0 = no count limit', (0, 1_000_000_000), True),
    'fsync_period_s': (1.0, 's: fsync once the oldest unsynced record is this old (checked '
                       'every quarter of it); 0 = no time limit. A power loss loses at most the '
                       'unsynced records; a killed process loses none', (0.0, 3600.0), True),
    'segment_records': (65536, 'records per store segment file; a full one is sealed',
                        (1, 1_000_000_000), True),
    'warn_throttle_s': (5.0, 's, at most one warning per kind (layout, duplicates, gaps, ...) '
                        'this often; may be changed at run time', (0.0, 3600.0), False),
}


def _sizes_from_contract(name):
    contract = load_contract(config_file(name, 'contracts'))
    return contract, compile_contract(contract).size, contract.bounds.dim


def _missing_bags(missing, task):
    """Say which demonstration bags do not exist, where they were looked for, how to make one."""
    where = ', '.join(['the working directory'] + [str(root) for root in package_roots()])
    return (f'no demonstration bag at {", ".join(missing)} (relative paths are looked for in '
            f'{where}). To record one for a sim_bridge task: `csil-ros train-expert --task '
            f'{task}` (locomotion tasks only: a SAC expert, CPU hours), then `csil-ros '
            f'record-demos --task {task} --episodes 25 -o {missing[0]}`. A robot gives its own '
            f'bags, or `demonstrations` (csil-ros import-demos)')


def load_demonstrations(value):
    """Return (DemonstrationSet or None, contract or None, obs_dim, action_dim) per parameters."""
    bags, contract = value('bags'), None
    if bags and value('demonstrations'):
        raise ValueError('give `demonstrations` or `bags`, not both')
    if value('contract'):
        contract, obs_dim, action_dim = _sizes_from_contract(value('contract'))
    demos = None
    if bags:
        if contract is None:
            raise ValueError('`bags` are imported through a contract: set `contract`')
        paths = [data_path(b) for b in bags]
        missing = [str(path) for path in paths if not path.exists()]
        if missing:
            raise ValueError(_missing_bags(missing, contract.name))
        demos, _, _ = import_demonstrations([str(path) for path in paths], contract,
                                            progress=False)
    elif value('demonstrations'):
        demos = DemonstrationSet.load(data_path(value('demonstrations')))
    if demos is not None and value('demo_episodes'):
        demos = demos.first_episodes(value('demo_episodes'))
    if demos is None and contract is None:
        raise ValueError('neither `demonstrations`/`bags` nor `contract` is set, so the '
                         'transition layout (obs_dim, action_dim) is unknown')
    if demos is not None and contract is not None and (
            (demos.obs_dim, demos.action_dim) != (obs_dim, action_dim)):
        raise ValueError(f'the demonstrations have obs_dim {demos.obs_dim} and action_dim '
                         f'{demos.action_dim}, the contract {contract.name!r} {obs_dim} and '
                         f'{action_dim}')
    if demos is not None:
        obs_dim, action_dim = demos.obs_dim, demos.action_dim
    return demos, contract, obs_dim, action_dim


class ReplayNode(Node):
    """Demonstrations, the durable transition store and the replay stream (module docstring)."""

    def __init__(self, **kwargs):
        """Declare parameters, load the demonstrations, open the store, create the topics."""
        super().__init__(NODE_NAME, **kwargs)
        declare(self, {k: v for k, v in PARAMETERS.items() if k != 'bags'})
        bags = descriptor('bags', *PARAMETERS['bags'])
        bags.dynamic_typing = True  # an empty default has no type; a list of strings is given
        self.declare_parameter('bags', [], bags)
        if not self._value('store_dir'):
            raise ValueError('`store_dir` is required: the folder of the transition store')
        self.demos, contract, self.obs_dim, self.action_dim = load_demonstrations(self._value)
        self.store = TransitionStore(
            data_path(self._value('store_dir')), self.obs_dim, self.action_dim,
            fsync_every=self._value('fsync_every_records'),
            fsync_period_s=self._value('fsync_period_s'),
            segment_records=self._value('segment_records'))
        self.batch_rows = self._value('stream_batch_rows')
        self.instance = uuid.uuid4().hex  # tells this process from the one before on the store
        self.counts = dict.fromkeys(('messages', 'rows', 'duplicates', 'layout_errors',
                                     'non_finite', 'invalid_ids', 'store_errors',
                                     'bad_requests', 'requests', 'served_rows'), 0)
        self._serving = {}  # learner -> [last replay_seq sent, last replay_seq to send]
        self._report_at = (time.monotonic(), 0, dict(self.counts), 0)
        self._warned = {}  # kind of trouble -> time of its last warning

        self._stream = self.create_publisher(Float64MultiArray, messages.REPLAY_STREAM_TOPIC,
                                             messages.STREAM_QOS)
        self._status = self.create_publisher(String, messages.REPLAY_STATUS_TOPIC,
                                             messages.STATUS_QOS)
        self._diagnostics = self.create_publisher(DiagnosticArray, messages.DIAGNOSTICS_TOPIC,
                                                  messages.DIAGNOSTICS_QOS)
        self._demonstrations = self.create_publisher(
            UInt8MultiArray, messages.DEMONSTRATIONS_TOPIC, messages.LATCHED_QOS)
        if self.demos is not None:
            self._demonstrations.publish(messages.bytes_message(self.demos.to_bytes()))
        self.create_subscription(Float64MultiArray, messages.TRANSITIONS_TOPIC,
                                 self._on_transitions, messages.STREAM_QOS)
        self.create_subscription(String, messages.REPLAY_REQUEST_TOPIC, self._on_request,
                                 messages.STATUS_QOS)
        self._serve_timer = self.create_timer(self._value('serve_period_s'), self._serve)
        self._serve_timer.cancel()  # runs only while a request is being answered
        self.create_timer(self._value('status_period_s'), self._report)
        if self.store.fsync_period_s > 0:
            self.create_timer(self.store.fsync_period_s / 4, self.store.sync_if_due)

        log = self.get_logger()
        source = (f'contract {contract.name!r}' if contract is not None else
                  'the demonstrations')
        log.info(f'layout {messages.column_label(self.obs_dim, self.action_dim)} (from {source})')
        if self.demos is None:
            log.info('no demonstrations to publish')
        else:
            log.info(f'publishing {self.demos.num_episodes} demonstration episodes '
                     f'({len(self.demos.observation)} transitions)')
        log.info(f'store {self.store.path}: {self.store.recovery_report.summary()}; '
                 f'instance {self.instance}')
        if self.store.recovery_report.truncated_file:
            log.warning(f'the store had a torn tail (an interrupted write): '
                        f'{self.store.recovery_report.truncated_records} records cut')

    def _value(self, name):
        value = self.get_parameter(name).value
        if name == 'bags':  # None: `bags: []` in a parameter file; a single path as a string
            value = [value] if isinstance(value, str) else list(value or [])
            if not all(isinstance(b, str) and b for b in value):
                raise ValueError(f'`bags` must be a list of paths, got {value!r}')
        return value

    def _warn(self, kind, text, error=False):
        """Log `text`, at most once per `warn_throttle_s` for each kind of trouble."""
        now = time.monotonic()
        if now - self._warned.get(kind, -float('inf')) < self._value('warn_throttle_s'):
            return
        self._warned[kind] = now
        log = self.get_logger()
        (log.error if error else log.warning)(text)

    def _publish_stream(self, seqs, rows):
        stream = np.column_stack((seqs.astype(np.float64), rows))
        for start in range(0, len(stream), self.batch_rows):
            self._stream.publish(messages.rows_message(
                stream[start:start + self.batch_rows], self.obs_dim, self.action_dim,
                header=messages.STREAM_HEADER))

    def _drop(self, rows, mask, kind, text):
        """Count and report the rows of `mask`; return the others."""
        if mask.any():
            self.counts[kind] += int(mask.sum())
            self._warn(kind, f'dropped {int(mask.sum())} transitions {text} '
                       f'({self.counts[kind]} so far)')
        return rows[~mask]

    def _on_transitions(self, msg):
        self.counts['messages'] += 1
        try:
            rows = messages.rows_from_message(msg, self.obs_dim, self.action_dim)
        except messages.LayoutError as err:
            self.counts['layout_errors'] += 1
            self._warn('layout_errors', f'dropped a transition message '
                       f'({self.counts["layout_errors"]} so far): {err}')
            return
        self.counts['rows'] += len(rows)
        rows = self._drop(rows, ~np.isfinite(rows).all(axis=1), 'non_finite',
                          'with NaN or inf values')
        rows = self._drop(rows, ~valid_ids(rows), 'invalid_ids',
                          'whose robot or seq is not a non-negative integer')
        rows = self._drop(rows, self.store.robots.duplicates(rows), 'duplicates',
                          'already stored (same robot and seq)')
        if not len(rows):
            return
        gaps = sum(self.store.robots.gaps.values())
        try:
            seqs = self.store.append(rows)
        except StoreError as err:
            self.counts['store_errors'] += len(rows)
            self._warn('store_errors', f'lost {len(rows)} transitions: {err}', error=True)
            return
        missing = sum(self.store.robots.gaps.values()) - gaps
        if missing > 0:
            self._warn('gaps', f'{missing} transitions never arrived (seq gaps, '
                       f'{gaps + missing} now; a resent row fills its gap)')
        self._publish_stream(seqs, rows)

    def _on_request(self, msg):
        try:
            request = messages.json_from_message(msg)
            learner, after = request.get('learner', ''), request['after']
            if not isinstance(after, int) or isinstance(after, bool) or after < 0:
                raise ValueError(f'"after" must be a non-negative integer, got {after!r}')
        except (ValueError, KeyError) as err:
            self.counts['bad_requests'] += 1
            self._warn('bad_requests', f'ignored a replay request '
                       f'({self.counts["bad_requests"]} so far): {err!r}: {msg.data[:200]!r}')
            return
        self.counts['requests'] += 1
        # Rows stored from now on reach the learner on the live stream: send up to here.
        if after < self.store.last_seq:
            self._serving[str(learner)] = [after, self.store.last_seq]
            self._serve_timer.reset()
            self.get_logger().info(f'learner {learner!r} asked for replay_seq > {after}: '
                                   f'sending {self.store.last_seq - after} rows')
        elif after > self.store.last_seq:
            self._warn('ahead', f'learner {learner!r} holds replay_seq up to {after}, but this '
                       f'store ends at {self.store.last_seq}: it was fed by another store')

    def _serve(self):
        for learner, (sent, end) in list(self._serving.items()):
            seqs, rows = self.store.read_after(sent, min(self.batch_rows, end - sent))
            if len(seqs):
                self._publish_stream(seqs, rows)
                self.counts['served_rows'] += len(seqs)
                self._serving[learner][0] = sent = int(seqs[-1])
            if not len(seqs) or sent >= end:
                del self._serving[learner]
        if not self._serving:
            self._serve_timer.cancel()

    def status(self) -> dict:
        """Return the fields of /csil/replay/status."""
        robots = self.store.robots
        return {
            'instance': self.instance,
            'stored': self.store.count, 'last_replay_seq': self.store.last_seq,
            'per_robot': {str(r): n for r, n in sorted(robots.count.items())},
            'per_robot_last_seq': {str(r): n for r, n in sorted(robots.last.items())},
            'per_robot_missing': {str(r): ranges for r, ranges in
                                  sorted(robots.missing(MISSING_RANGES_SHOWN).items())},
            'gaps': sum(robots.gaps.values()), 'filled': sum(robots.filled.values()),
            'restarts': sum(robots.restarts.values()),
            'duplicates': self.counts['duplicates'],
            'layout_errors': self.counts['layout_errors'],
            'non_finite': self.counts['non_finite'], 'invalid_ids': self.counts['invalid_ids'],
            'store_errors': self.counts['store_errors'],
            'received_rows': self.counts['rows'], 'requests': self.counts['requests'],
            'bad_requests': self.counts['bad_requests'],
            'served_rows': self.counts['served_rows'], 'serving': len(self._serving),
            'unsynced': self.store.unsynced,
            'demonstrations': 0 if self.demos is None else len(self.demos.observation),
            'recovery': self.store.recovery_report.as_dict()}

    def _report(self):
        fields = self.status()
        self._status.publish(messages.json_message(fields))
        now, gaps = time.monotonic(), fields['gaps']
        then, stored, counts, gaps_then = self._report_at
        self._report_at = (now, fields['stored'], dict(self.counts), gaps)
        rate = (fields['stored'] - stored) / max(now - then, 1e-9)
        trouble = [f'{n} {what}' for n, what in (
            (self.counts['layout_errors'] - counts['layout_errors'], 'messages of another layout'),
            (self.counts['non_finite'] - counts['non_finite'], 'non-finite rows'),
            (self.counts['invalid_ids'] - counts['invalid_ids'], 'rows with bad ids'),
            (self.counts['duplicates'] - counts['duplicates'], 'duplicates'),
            (gaps - gaps_then, 'missing transitions (gaps)'),
            (self.counts['store_errors'] - counts['store_errors'], 'rows lost to store errors'),
        ) if n]
        level = (DiagnosticStatus.ERROR if self.counts['store_errors'] > counts['store_errors']
                 else DiagnosticStatus.WARN if trouble else DiagnosticStatus.OK)
        values = {key: value for key, value in fields.items() if not isinstance(value, dict)}
        values.update(stored_per_s=f'{rate:.1f}', store=str(self.store.path))
        self._diagnostics.publish(messages.diagnostics_message(
            self.get_clock().now().nanoseconds, f'{self.get_name()}: replay', level,
            f'last {now - then:.1f} s: ' + ', '.join(trouble) if trouble
            else f'{rate:.1f} transitions/s stored', values))

    def destroy_node(self):
        """Close the store (fsync) and destroy the node."""
        self.store.close()
        super().destroy_node()


def main(argv=None):
    """Run the replay node until SIGINT or SIGTERM; return the exit status."""
    args = [NODE_NAME] + list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, description=__doc__.strip().splitlines()[0],
        epilog=help_text(PARAMETERS, NODE_NAME),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(remove_ros_args(args)[1:])  # only --help: the rest are ROS arguments
    dump_stacks_on_sigusr1()
    stop = StopSignals()  # SIGINT and SIGTERM: startup.py says why not rclpy's handlers
    try:  # a refused start destroys its half-made node first (startup.py) and exits at once
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = construct(ReplayNode, stop)
    except (ValueError, OSError, ParameterException, ContractError, BagError, ImportFailed,
            StoreError, StoreCorruption) as err:
        print(f'{NODE_NAME}: error: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:
        rclpy.try_shutdown()
        return 0
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        spin_until_stopped(executor, stop)
    finally:
        stop.ignore()  # a second signal may not cut the store's close short
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
