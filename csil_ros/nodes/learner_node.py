"""
The learner node: demonstrations and the replay stream in, policy weights out (README Protocol).

    ros2 run csil_ros learner --ros-args -p run_dir:=runs/push -p bc.steps:=25000

It waits for the latched demonstration set, then a worker thread (learner_worker.py) runs BC,
publishes weights version 1, pretrains the critic and updates at the rate the samples-per-insert
limiter (csil_ros/core/rate_limiter.py) allows, while this node's executor takes the replay
stream (learner_stream.py keeps it in replay_seq order and asks for what is missing), reports
/csil/learner/status about 5 times a second (and at once when a paced producer waits on a new
accept_until) and /diagnostics once a second. TensorBoard scalars go to run_dir/tensorboard.

SIGINT or SIGTERM stops the worker at its next update (or pretraining metrics step), writes the
final weights (run_dir/policy.safetensors, published too) and checkpoint, and exits 0; a worker
that fails (a diverged update, a policy file of another architecture) makes the node exit 1
without overwriting the last good checkpoint; a diverged update also leaves
run_dir/diverged.json with the error, which the sample-efficiency harness records.
"""

import argparse
from pathlib import Path
import sys
import threading
import time

from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.rate_limiter import RateLimiter
from csil_ros.core.runtime import resolve_device, set_torch_threads
from csil_ros.core.serialization import policy_info, PolicyFormatError
from csil_ros.nodes.learner_parameters import learner_config, PARAMETERS, run_paths
from csil_ros.nodes.learner_worker import LearnerWorker, WorkerSettings
from csil_ros.nodes.messages import (bytes_from_message, bytes_message, DEMONSTRATIONS_TOPIC,
                                     diagnostics_message, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC,
                                     json_from_message, json_message, LATCHED_QOS, LayoutError,
                                     LEARNER_STATUS_TOPIC, REPLAY_REQUEST_TOPIC,
                                     REPLAY_STATUS_TOPIC, REPLAY_STREAM_TOPIC,
                                     rows_from_message, STATUS_QOS, STREAM_HEADER, STREAM_QOS,
                                     WEIGHTS_TOPIC)
from csil_ros.nodes.parameters import declare, help_text
from csil_ros.nodes.startup import (construct, dump_stacks_on_sigusr1, spin_until_stopped,
                                    StopSignals)
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray

MAX_DEMONSTRATION_BYTES = 1 << 30  # a demonstration set is bigger than any policy
# Gap requests go out at most this often: the replay node answers a request by sending from its
# `after` on, replacing what it was sending that learner, so during a refill (live rows arrive
# ahead of the refilled ones and look like gaps) one request a second keeps it going.
REQUEST_REPEAT_S = 1.0
JOIN_TIMEOUT_S = 120.0  # the worker's final checkpoint must be written within this


class LearnerNode(Node):
    """The asynchronous learner (module docstring); torch runs only in its worker thread."""

    def __init__(self, **kwargs):
        """Declare parameters, read a checkpoint of run_dir, create topics and timers."""
        super().__init__('learner', **kwargs)
        self.values = declare(self, PARAMETERS)
        self.config = learner_config(self.values)
        set_torch_threads(self.values['torch_threads'])
        resolve_device(self.config.device)  # cuda asked for where there is none: fail now
        self.paths = run_paths(self.values['run_dir'])
        self.paths['root'].mkdir(parents=True, exist_ok=True)
        self.resume = None
        if self.paths['checkpoint'].is_file():
            self.resume = load_checkpoint(self.paths['checkpoint'])
            if self.resume['node']['method'] != self.config.method:
                raise ValueError(f'{self.paths["checkpoint"]} is a {self.resume["node"]["method"]}'
                                 f' run, not {self.config.method}: use another run_dir')
        pretrained = self.values['pretrained_policy']
        if pretrained and not self.resume:
            if not Path(pretrained).is_file():
                raise FileNotFoundError(f'pretrained_policy: no file at {pretrained}')
            try:  # refuse a file that is not a policy now, not after the demonstrations came
                policy_info(Path(pretrained).read_bytes())
            except PolicyFormatError as err:
                raise ValueError(f'pretrained_policy {pretrained}: {err}') from None
        counts = self.resume['node'] if self.resume else {}
        self.limiter = RateLimiter(self.values['updates_per_transition'],
                                   self.values['min_online_transitions'],
                                   self.values['insert_tolerance'],
                                   int(counts.get('inserts', 0)), int(counts.get('updates', 0)))
        self.worker = None
        self.counts = {'layout_errors': 0, 'requests': 0, 'ignored_before_demonstrations': 0}
        self._heard = False  # a stream message arrived since the last resync tick
        self._requested_at = 0.0  # time of the last request
        self._announced = 0  # accept_until of the last status
        self._status_lock = threading.Lock()  # status goes out from the executor and the worker

        self._weights = self.create_publisher(UInt8MultiArray, WEIGHTS_TOPIC, LATCHED_QOS)
        self._status = self.create_publisher(String, LEARNER_STATUS_TOPIC, STATUS_QOS)
        self._request = self.create_publisher(String, REPLAY_REQUEST_TOPIC, STATUS_QOS)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                                  DIAGNOSTICS_QOS)
        self.create_subscription(UInt8MultiArray, DEMONSTRATIONS_TOPIC, self._on_demonstrations,
                                 LATCHED_QOS)
        self.create_subscription(Float64MultiArray, REPLAY_STREAM_TOPIC, self._on_stream,
                                 STREAM_QOS)
        self.create_subscription(String, REPLAY_STATUS_TOPIC, self._on_replay_status,
                                 STATUS_QOS)
        for topic in self.values['episode_topics']:
            self.create_subscription(String, topic, self._on_episode, STATUS_QOS)
        self.create_timer(self.values['status_period_s'], self._publish_status)
        self.create_timer(self.values['diagnostics_period_s'], self._report)
        self.create_timer(self.values['resync_period_s'], self._resync)
        self.get_logger().info(
            f'{self.config.method} learner, run folder {self.paths["root"]}'
            + (f', resuming at update {self.limiter.updates}' if self.resume else '')
            + f', device {self.config.device}; waiting for {DEMONSTRATIONS_TOPIC}')

    def _warn(self, text):
        self.get_logger().warning(text, throttle_duration_sec=5.0)

    def _on_demonstrations(self, msg):
        if self.worker is not None:
            self.get_logger().info('demonstrations received again: the running learner keeps '
                                   'the set it started with')
            return
        try:
            demos = DemonstrationSet.from_bytes(bytes_from_message(msg, MAX_DEMONSTRATION_BYTES))
        except ValueError as err:
            self.get_logger().error(f'refused the demonstration set: {err}')
            return
        self.get_logger().info(
            f'demonstrations: {demos.num_episodes} episodes, {len(demos.observation)} '
            f'transitions, observation {demos.obs_dim}, action {demos.action_dim}')
        v = self.values
        settings = WorkerSettings(
            paths=self.paths, pretrained_policy=v['pretrained_policy'],
            publish_every_updates=v['publish_every_updates'],
            publish_every_s=v['publish_every_s'],
            checkpoint_every_updates=v['checkpoint_every_updates'],
            metrics_every=v['metrics_every_updates'])
        self.worker = LearnerWorker(self.config, demos, settings, self.limiter,
                                    self._publish_weights, self._announce_if_waited,
                                    self.get_logger(), self.resume)
        self.worker.start()
        self._send_request(0, force=True)

    def _publish_weights(self, data):
        self._weights.publish(bytes_message(data))
        self.get_logger().info(f'published weights version {self.worker.weights_version} '
                               f'at update {self.limiter.updates}')

    def _on_stream(self, msg):
        self._heard = True
        if self.worker is None:
            self.counts['ignored_before_demonstrations'] += 1  # asked for again once started
            return
        try:
            rows = rows_from_message(msg, self.worker.obs_dim, self.worker.action_dim,
                                     STREAM_HEADER)
        except LayoutError as err:
            self.counts['layout_errors'] += 1
            self._warn(f'refused a replay stream message: {err}')
            return
        gap_after = self.worker.tracker.accept(rows)
        if gap_after is not None:
            self._send_request(gap_after)

    def _send_request(self, after, force=False):
        now = time.monotonic()
        if not force and now - self._requested_at < REQUEST_REPEAT_S:
            return
        self._requested_at = now
        self.counts['requests'] += 1
        self._request.publish(json_message({'learner': self.get_name(), 'after': int(after)}))

    def _resync(self):
        if self.worker is not None and not self._heard:
            self._send_request(self.worker.tracker.last_held, force=True)
        self._heard = False

    def _on_replay_status(self, msg):
        try:
            last = int(json_from_message(msg)['last_replay_seq'])
        except (KeyError, TypeError, ValueError):
            return
        if self.worker is not None:
            self.worker.tracker.note_replay_status(last)

    def _on_episode(self, msg):
        try:
            report = json_from_message(msg)
            float(report['return']), int(report['robot']), int(report['episode'])
        except (KeyError, TypeError, ValueError) as err:
            self._warn(f'ignored an episode report: {err}')
            return
        if self.worker is not None:
            self.worker.add_report(report)

    def phase(self) -> str:
        """Return the phase the status reports."""
        if self.worker is None:
            return 'waiting_for_demonstrations'
        return 'failed' if self.worker.error else self.worker.phase

    def status(self) -> dict:
        """Return the fields of /csil/learner/status."""
        worker = self.worker
        return {
            'phase': self.phase(), 'method': self.config.method, 'updates': self.limiter.updates,
            'online_transitions': self.limiter.inserts,
            'accept_until': self.limiter.accept_until(),
            'weights_version': worker.weights_version if worker else 0,
            'updates_per_s': round(worker.updates_per_s, 2) if worker else 0.0,
            'last_replay_seq': worker.tracker.last_held if worker else 0,
            'buffer_size': worker.buffer_size if worker else 0,
            'evaluation_transitions': worker.tracker.evaluation if worker else 0}

    def _publish_status(self):
        with self._status_lock:
            fields = self.status()
            self._announced = fields['accept_until']
            self._status.publish(json_message(fields))

    def _announce_if_waited(self):
        """After an update: tell a producer paced at the last accept_until that it may go on."""
        if self.limiter.inserts >= self._announced and \
                self.limiter.accept_until() > self._announced:
            self._publish_status()

    def _report(self):
        fields = self.status()
        tracker = self.worker.tracker if self.worker else None
        if tracker:
            fields.update(stream_rows=tracker.rows, duplicates=tracker.duplicates,
                          gaps=tracker.gaps)
        fields.update(self.counts)
        level, text = DiagnosticStatus.OK, f'{fields["phase"]}, {fields["updates"]} updates'
        if self.worker is not None and self.worker.error:
            level, text = DiagnosticStatus.ERROR, 'the learner worker failed'
        elif self.counts['layout_errors']:
            level = DiagnosticStatus.WARN
            text += f', {self.counts["layout_errors"]} refused stream messages'
        self._diagnostics.publish(diagnostics_message(
            self.get_clock().now().nanoseconds, f'{self.get_name()}: {self.config.method}',
            level, text, fields, hardware_id=self.config.device))

    def failed(self) -> bool:
        """Return whether the worker ended with an error."""
        return self.worker is not None and not self.worker.is_alive() and bool(self.worker.error)

    def shutdown(self) -> int:
        """Stop the worker (final weights and checkpoint); return the exit status."""
        if self.worker is None:
            return 0
        self.worker.stop()
        self.worker.join(timeout=JOIN_TIMEOUT_S)
        if self.worker.is_alive():
            self.get_logger().error(f'the worker did not stop within {JOIN_TIMEOUT_S:g} s')
            return 1
        return 1 if self.worker.error else 0


def main(argv=None):
    """Run the learner until SIGINT or SIGTERM; return the exit status."""
    args = ['learner'] + list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog='learner', description=__doc__.strip().splitlines()[0],
        epilog=help_text(PARAMETERS, 'learner'),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(remove_ros_args(args)[1:])  # only --help: the rest are ROS arguments
    dump_stacks_on_sigusr1()
    stop = StopSignals()  # SIGINT and SIGTERM: startup.py says why not rclpy's handlers
    try:  # a refused start destroys its half-made node first (startup.py) and exits at once
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = construct(LearnerNode, stop)
    except (ValueError, OSError, ParameterException, RuntimeError) as err:
        print(f'learner: error: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:  # no worker yet: nothing to save
        rclpy.try_shutdown()
        return 0
    # From here a signal only sets the flag, so the worker is stopped and the final checkpoint
    # written while the context (and the weights publisher) still works.
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        spin_until_stopped(executor, stop, done=node.failed)
    finally:
        code = node.shutdown()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
