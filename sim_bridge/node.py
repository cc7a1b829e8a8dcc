"""
The bridge node: a MuJoCo task behind the topics a robot driver speaks (sim_bridge.messages).

    ros2 run csil_ros sim_bridge --ros-args --params-file config/sim_bridge.yaml -p mode:=lockstep

Modes:

* ``realtime``: a timer steps the task at the control rate with a zero-order hold of the last
  command, as a robot does. A tick without a new command since the previous tick counts as a
  late or missing command (from the first command on: before it nobody is driving). A tick
  that comes a period or more late (a host too loaded to keep the rate; rcl timers skip the
  calls they missed) counts the periods it skipped, so the rate shortfall is reported.
* ``lockstep``: each received command advances exactly one control step, and the new
  observation is published right after, so experiments run as fast as the learner. Header
  stamps follow simulated time (node start + steps * control period).

Episodes: the start event and first observation are published at start and after each reset;
an episode ends at termination or the time limit (end event with success and return) or when
the ``reset`` service (std_srvs/Trigger) is called. After an automatic end the next episode
starts at the next tick (realtime) or with the next command, which is not applied (lockstep):
that command answers the last observation of the ended episode, so a client that answers every
observation with one command stays in step. A refused command is answered with the unchanged
observation in lockstep.

Commands outside the bounds are clamped and counted; commands of the wrong length, with NaN or
inf values, or with a layout naming other joints are refused, counted, and logged (rate
limited). /diagnostics reports the counts about once a second.
"""

import argparse
import sys
import time

from csil_ros.nodes.startup import (construct, dump_stacks_on_sigusr1, spin_until_stopped,
                                    StopSignals)
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from sim_bridge.messages import (COMMAND, command_values, diagnostics_message, DIAGNOSTICS_TOPIC,
                                 EVENT, event_message, QOS, StateMessages)
from sim_bridge.runner import TaskRunner
from sim_bridge.tasks import DEFAULT_TASK, TASK_NAMES
from std_srvs.srv import Trigger

MODES = ('realtime', 'lockstep')
# name -> (default, description with unit, (low, high) or None, read-only). The same defaults
# are in config/sim_bridge.yaml (a test keeps the two equal).
PARAMETERS = {
    'task': (DEFAULT_TASK, f'task name, one of {", ".join(TASK_NAMES)}', None, True),
    'mode': ('realtime', "'realtime' (timer at the control rate, zero-order hold) or "
             "'lockstep' (one control step per received command)", None, True),
    'seed': (0, 'seed of the first episode; later episodes continue its generator',
             (0, 2**31 - 1), True),
    'control_rate_hz': (0.0, "Hz, realtime tick rate; 0 = the task's control rate (push 20 Hz),"
                        ' at which simulated time keeps pace with the wall clock',
                        (0.0, 1000.0), True),
    'republish_period_s': (1.0, "s, lockstep: republish an episode's first observation this "
                           'often until its first command arrives (late subscribers)',
                           (0.05, 60.0), True),
    'diagnostics_period_s': (1.0, 's, period of the /diagnostics status', (0.1, 60.0), True),
    'warn_throttle_s': (5.0, 's, at most one warning per kind (refused, clamped commands) this '
                        'often; may be changed at run time', (0.0, 3600.0), False),
}


def _descriptor(name, default, description, limits, read_only):
    descriptor = ParameterDescriptor(name=name, description=description, read_only=read_only)
    if isinstance(default, float):
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=limits[0], to_value=limits[1], step=0.0)]
    elif isinstance(default, int):
        descriptor.integer_range = [IntegerRange(from_value=limits[0], to_value=limits[1], step=1)]
    return descriptor


class SimBridgeNode(Node):
    """A task env published as robot topics, stepped by ROS commands (module docstring)."""

    def __init__(self, **kwargs):
        """Declare parameters; build the task, publishers, subscription, service and timers."""
        super().__init__('sim_bridge', **kwargs)
        for name, (default, *rest) in PARAMETERS.items():
            self.declare_parameter(name, default, _descriptor(name, default, *rest))
        value = self._parameter
        self.mode = value('mode')
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        self.runner = TaskRunner(value('task'), value('seed'))
        env = self.runner.env
        self.state_messages = StateMessages(env)
        self.period_ns = int(round(1e9 / env.control_rate_hz))  # simulated time per step
        self._outputs = {topic.name: self.create_publisher(topic.cls, topic.name, QOS)
                         for topic in self.state_messages.topics}
        self._events = self.create_publisher(EVENT.cls, EVENT.name, QOS)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, QOS)
        self.create_subscription(COMMAND.cls, COMMAND.name, self._on_command, QOS)
        self.create_service(Trigger, 'reset', self._on_reset)

        self.missed = 0  # realtime ticks without a new command, once commands have arrived
        self.skipped_periods = 0  # realtime control periods without a tick (a loaded host)
        self.episodes_completed = 0
        self._held = self._pending = None  # realtime: applied and newest received command
        self._commanded = False  # realtime: a command has arrived at some point
        self._ended = False  # the episode has ended and the next one is not yet announced
        self._waiting_first = True  # lockstep: no command yet in this episode
        self._last = []  # the latest observation's (topic, message), for republishing
        self._tick = 0  # lockstep: control periods of simulated time since the start
        self._t0 = self.get_clock().now().nanoseconds
        self._report_at = (time.monotonic(), 0, 0, 0, 0)  # time, steps, refused, missed, skipped

        rate = value('control_rate_hz') or env.control_rate_hz
        self.tick_period_s = 1.0 / rate
        self._last_tick = None  # realtime: monotonic time of the previous tick
        if self.mode == 'realtime':
            self.create_timer(self.tick_period_s, self._on_tick)
        else:
            self.create_timer(value('republish_period_s'), self._republish)
        self.create_timer(value('diagnostics_period_s'), self._report)
        self.runner.reset()
        self._announce()
        self.get_logger().info(
            f'task {self.runner.task!r} ({", ".join(env.joint_names)}), {self.mode} mode'
            + (f' at {rate:g} Hz' if self.mode == 'realtime' else '')
            + f', seed {value("seed")}; publishing {", ".join(self._outputs)}')

    def _parameter(self, name):
        return self.get_parameter(name).value

    def _now(self):
        if self.mode == 'lockstep':
            return self._t0 + self._tick * self.period_ns
        return self.get_clock().now().nanoseconds

    def _publish_state(self):
        self._last = self.state_messages.messages(self.runner.robot_state(), self._now())
        for topic, msg in self._last:
            self._outputs[topic.name].publish(msg)

    def _announce(self):
        """Publish the start event and first observation of the episode just reset."""
        self._events.publish(event_message(self.runner.episode.start_event()))
        self._publish_state()
        self._ended = False
        self._waiting_first = True
        self._held = np.zeros(self.runner.action_dim)
        self._pending = None

    def _finish(self):
        self._events.publish(event_message(self.runner.episode.end_event()))
        self.episodes_completed += 1
        self._ended = True

    def _next_episode(self):
        self._tick += 1  # lockstep: the reset takes one control period of simulated time
        self.runner.reset()
        self._announce()

    def _step(self, physical):
        if self.mode == 'lockstep':
            self._tick += 1
        ended = self.runner.step(physical)
        self._publish_state()
        if ended:
            self._finish()

    def _warn(self, text):
        self.get_logger().warning(
            text, throttle_duration_sec=self._parameter('warn_throttle_s'))

    def _on_command(self, msg):
        if self.mode == 'lockstep' and self._ended:
            self._next_episode()
            return
        values, label = command_values(msg)
        clamped = self.runner.counts.clamped
        physical, reason = self.runner.check(values, label)
        if physical is None:
            self._warn(f'refused a command ({self.runner.counts.refused} so far): {reason}')
            if self.mode == 'lockstep':
                for topic, last in self._last:  # nothing moved: say so to a waiting client
                    self._outputs[topic.name].publish(last)
            return
        if self.runner.counts.clamped > clamped:
            self._warn(f'clamped a command to the bounds ({self.runner.counts.clamped} so far): '
                       f'{values.tolist()}')
        if self.mode == 'realtime':
            self._pending, self._commanded = physical, True
            return
        self._waiting_first = False
        self._step(physical)

    def _on_tick(self):
        now = time.monotonic()
        if self._last_tick is not None:
            self.skipped_periods += max(0, round((now - self._last_tick) / self.tick_period_s) - 1)
        self._last_tick = now
        if self._ended:
            self._next_episode()
            return
        if self._pending is not None:
            self._held, self._pending = self._pending, None
        elif self._commanded:
            self.missed += 1
        self._step(self._held)

    def _on_reset(self, request, response):
        if not self._ended:
            self.runner.end_early()
            self._finish()
        self._next_episode()
        response.success = True
        response.message = f'episode {self.runner.episode.number} started'
        return response

    def _republish(self):
        if self._waiting_first and not self._ended:
            for topic, msg in self._last:
                self._outputs[topic.name].publish(msg)

    def _report(self):
        now, counts = time.monotonic(), self.runner.counts
        then, steps, refused, missed, skipped = self._report_at
        self._report_at = (now, self.runner.total_steps, counts.refused, self.missed,
                           self.skipped_periods)
        rate = (self.runner.total_steps - steps) / max(now - then, 1e-9)
        trouble = [f'{n} {what} in the last {now - then:.1f} s' for n, what in (
            (counts.refused - refused, 'refused commands'),
            (self.missed - missed, 'late or missing commands'),
            (self.skipped_periods - skipped, 'skipped control periods (host too slow)')) if n]
        values = {
            'task': self.runner.task, 'mode': self.mode, 'steps_per_s': f'{rate:.1f}',
            'steps': self.runner.total_steps, 'episode': self.runner.episode.number,
            'episodes_completed': self.episodes_completed,
            'late_or_missing_commands': self.missed, 'skipped_periods': self.skipped_periods,
            'applied_commands': counts.applied,
            'clamped_commands': counts.clamped, 'refused_commands': counts.refused,
            'refused_wrong_length': counts.wrong_length,
            'refused_non_finite': counts.non_finite, 'refused_mislabelled': counts.mislabelled}
        level = DiagnosticStatus.WARN if trouble else DiagnosticStatus.OK
        self._diagnostics.publish(diagnostics_message(
            self.get_clock().now().nanoseconds, f'{self.get_name()}: {self.runner.task}', level,
            '; '.join(trouble) or f'{rate:.1f} steps/s', values))


def _parameter_help():
    lines = [f'  {name} (default {default!r}{", read-only" if read_only else ""}): {text}'
             for name, (default, text, _, read_only) in PARAMETERS.items()]
    return '\n'.join(
        ['ROS parameters (-p name:=value, or --params-file config/sim_bridge.yaml):'] + lines)


def main(argv=None):
    """Run the bridge until SIGINT or SIGTERM; return the exit status."""
    args = ['sim_bridge'] + list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog='sim_bridge', description=__doc__.strip().splitlines()[0],
        epilog=_parameter_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(remove_ros_args(args)[1:])  # only --help: the rest are ROS arguments
    dump_stacks_on_sigusr1()
    stop = StopSignals()  # SIGINT and SIGTERM: startup.py says why not rclpy's handlers
    try:  # a refused start destroys its half-made node first (startup.py) and exits at once
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = construct(SimBridgeNode, stop)
    except (ValueError, ParameterException) as err:  # a bad parameter value or task name
        print(f'sim_bridge: error: {err}', file=sys.stderr)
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
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
