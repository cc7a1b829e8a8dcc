"""
The policy node: robot observations -> commands, with hot-swapped weights, and transitions.

    ros2 run csil_ros policy --ros-args -p contract:=push -p robot_id:=0

The observation is built with the interface contract (csil_ros/contract) from the robot's
topics, all relative names (the node runs in the robot's namespace) with the bridge's QoS. The
command goes to the contract's action topic as std_msgs/Float64MultiArray in physical units,
labelled with the commanded joints. Triggers:

* ``observation``: act as soon as every observation topic delivered its message with a new
  header stamp (a lockstep bridge steps once per command and waits for the next).
* ``timer``: act at the control rate on the newest observation, as a real robot runs; a tick
  without a new observation sends nothing (the robot holds its last command) and is counted,
  until the newest observation is stale (below).

Weights arrive latched on /csil/policy_weights and are parsed on their own thread
(csil_ros/nodes/policy_weights.py); the control
path only swaps a reference at the safe point (``swap_at``). Bytes that do not parse, another
architecture, NaN/inf, or a version not newer than the active one are refused and counted; the
last good policy stays. Until the first weights arrive no command is sent. Collection episodes
sample the policy, evaluation episodes use its mode tanh(loc). Weights with an action chunk H
are called once per H actions, sent open loop, and swapped only at a chunk boundary
(csil_ros/nodes/chunks.py).

No command is ever computed from a bad observation (NaN/inf, or not fitting the contract) or a
stale one: the robot gets the safe behaviour instead (``safe_behaviour``: hold, fixed, silent;
csil_ros/nodes/safety.py), /diagnostics warns, and the transition of the action before is
dropped. Stale, timer trigger: the newest observation is older than
``stale_observation_timeout_s``; the safe behaviour then goes out at every tick. Stale,
observation trigger: the node answered the newest observation and no new one came for that
long; this node sends one command per observation, never one on its own (a lockstep robot
steps once per command: an extra command would shift every later one by a step), so it
reports the spell (ERROR) and answers the first observation after it with the safe behaviour.
Commands are clamped to the contract's bounds and, with ``max_command_change``, rate-limited.

Every executed transition goes to /csil/transitions (csil_ros/nodes/episodes.py has the
bookkeeping), every recorded episode to policy/episodes, each held until its topic has a reader,
transitions resent until /csil/replay/status shows them stored (csil_ros/nodes/outbox.py), and
/diagnostics reports rates, latencies and counts about once a second (policy_diagnostics.py).
"""

import argparse
from collections import Counter
import functools
import json
import sys
import time

from csil_ros.contract import compile_contract, ContractError, load_contract
from csil_ros.nodes.chunks import ChunkExecutor
from csil_ros.nodes.episodes import (COLLECT, DONE, EpisodeTracker, EVALUATE,
                                     EvaluationSchedule, StampedObservations)
from csil_ros.nodes.messages import (bytes_from_message, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC,
                                     EPISODES_TOPIC, json_from_message,
                                     json_message, LATCHED_QOS, LayoutError,
                                     LEARNER_STATUS_TOPIC, MAX_JSON_CHARS,
                                     REPLAY_STATUS_TOPIC, REPORTS_QOS, rows_message,
                                     STATUS_QOS, STREAM_QOS, TRANSITIONS_TOPIC, WEIGHTS_TOPIC)
from csil_ros.nodes.outbox import Outbox, TransitionOutbox
from csil_ros.nodes.parameters import declare, help_text
from csil_ros.nodes.paths import config_file
from csil_ros.nodes.policy_contract import check_contract, command_label, message_class, relative
from csil_ros.nodes.policy_diagnostics import PolicyDiagnostics
from csil_ros.nodes.policy_parameters import PARAMETERS, SWAP_POINTS, TRIGGERS
from csil_ros.nodes.policy_weights import WeightsReceiver
from csil_ros.nodes.safety import CommandGuard
from csil_ros.nodes.startup import (construct, dump_stacks_on_sigusr1, spin_until_stopped,
                                    StopSignals)
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from sim_bridge.messages import command_message, QOS, stamp_ns
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
import torch

WARN_THROTTLE_S = 5.0  # at most one warning of a kind this often
MAX_HELD = 50_000  # transitions (about 16 MB) or reports held while their topic has no reader


def _sent(info) -> int:
    """Return a message's publication time in ns from its message info (None: not given)."""
    return info.get('source_timestamp') or None  # an rmw without source timestamps gives 0


class PolicyNode(PolicyDiagnostics, Node):
    """Acts on one robot's observations with the newest good weights (module docstring)."""

    def __init__(self, **kwargs):
        """Declare parameters, compile the contract, create subscriptions, publishers, timers."""
        super().__init__('policy', **kwargs)
        p = self.p = declare(self, PARAMETERS)
        for name, choices in (('trigger', TRIGGERS), ('swap_at', SWAP_POINTS)):
            if p[name] not in choices:
                raise ValueError(f"{name} must be one of {', '.join(choices)}, got {p[name]!r}")
        torch.set_num_threads(p['torch_threads'])
        contract = load_contract(config_file(p['contract'], 'contracts'))
        self.compiled = compile_contract(contract)
        self.bounds = contract.bounds
        self.obs_dim, self.action_dim = self.compiled.size, contract.bounds.dim
        check_contract(contract, self.compiled)
        self.label = command_label(contract)
        self.guard = CommandGuard(contract.bounds, p['safe_behaviour'], p['safe_command'],
                                  p['max_command_change'])
        self.chunks = ChunkExecutor(self.action_dim)  # the running action chunk
        self.assembler = StampedObservations(self.compiled)
        self.tracker = EpisodeTracker(
            p['robot_id'], EvaluationSchedule(p['eval_every_steps'], p['eval_episodes'],
                                              p['max_env_steps']),
            first_observation_starts_episode=p['trigger'] == 'observation')
        # Robots of one experiment share `seed`: each draws its own noise.
        self.generator = torch.Generator().manual_seed(int(np.random.SeedSequence(
            [p['seed'], p['robot_id']]).generate_state(1)[0]))
        self.policy, self.version = None, 0  # the active policy and its weights version
        self._accept_until = 0.0  # from /csil/learner/status (pacing); 0 until one arrives
        self._observation = None  # the newest observation vector
        self._observed_at = None  # time.monotonic() when it was complete
        self._answered_at = None  # time.monotonic() of the latest command or safe behaviour
        self._waited = False  # the newest observation was held back (pacing) before its command
        self._bad = False  # timer trigger: the newest observation is bad, not yet answered
        self._stale = False  # in a stale spell (module docstring)
        self._done = False  # max_env_steps and the final evaluation are done: no more commands
        self._timer_at = time.monotonic()  # the tick or stale watch timer's latest call
        self.counts = Counter()  # commands, refused observations and events, missed ticks, ...
        self._inference, self._latency = [], []  # seconds, since the last /diagnostics
        self._report_at = (time.monotonic(), 0)  # time and command count of the last report
        self._resyncs = 0
        self._refused_before = 0  # bad observations and actions at the last /diagnostics

        # Events first: of the messages ready at one wait, the executor takes them in the
        # order the subscriptions were made, and an end event is due before the next
        # episode's first observation. Both callbacks take the message info: its source
        # timestamp places a start event among the observations (EpisodeTracker._anchor).
        self._episodes_spec = contract.episodes
        self.create_subscription(message_class(contract.episodes.msgtype),
                                 relative(contract.episodes.topic), self._on_event, QOS)
        for topic, vectorizer in self.compiled.observation_topics.items():
            self.create_subscription(message_class(vectorizer.msgtype), relative(topic),
                                     functools.partial(self._on_observation, topic), QOS)
        self.create_subscription(UInt8MultiArray, WEIGHTS_TOPIC, self._on_weights, LATCHED_QOS)
        if p['pace_to_learner']:
            self.create_subscription(String, LEARNER_STATUS_TOPIC, self._on_status, STATUS_QOS)
        # Parsed weights wake the control path, which may have an observation waiting.
        self._weights_ready = self.create_guard_condition(self._act_on_observation)
        self.weights = WeightsReceiver(self.obs_dim, self.action_dim,
                                       self._weights_ready.trigger, self.get_logger())
        self._command = self.create_publisher(Float64MultiArray,
                                              relative(contract.action.topic), QOS)
        self._transitions = self.create_publisher(Float64MultiArray, TRANSITIONS_TOPIC,
                                                  STREAM_QOS)
        self._episodes = self.create_publisher(String, EPISODES_TOPIC, REPORTS_QOS)
        # Held until the replay node (or the runner) reads them, transitions resent until the
        # replay's status shows them stored: csil_ros/nodes/outbox.py.
        self._outbox_rows = TransitionOutbox(self._transitions, lambda row: rows_message(
            row[None], self.obs_dim, self.action_dim), MAX_HELD, p['robot_id'])
        self.create_subscription(String, REPLAY_STATUS_TOPIC, self._on_replay_status,
                                 STATUS_QOS)
        self._outbox_reports = Outbox(self._episodes, json_message, MAX_HELD)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                                  DIAGNOSTICS_QOS)
        self.rate = p['control_rate_hz'] or contract.control_rate_hz
        if p['trigger'] == 'timer':
            self.create_timer(1.0 / self.rate, self._on_tick)
        else:
            self.create_timer(min(0.1, p['stale_observation_timeout_s'] / 2), self._watch)
        self.create_timer(p['diagnostics_period_s'], self._report)
        self.get_logger().info(
            f'contract {contract.name!r} ({self.obs_dim}-d observation from '
            f'{", ".join(relative(t) for t in self.compiled.observation_topics)}; '
            f'{self.action_dim}-d command on {relative(contract.action.topic)}), robot '
            f'{p["robot_id"]}, {p["trigger"]} trigger'
            + (f' at {self.rate:g} Hz' if p['trigger'] == 'timer' else '')
            + '; waiting for weights')

    def _warn(self, text):
        self.get_logger().warning(text, throttle_duration_sec=WARN_THROTTLE_S)

    def _on_observation(self, topic, msg, info):
        result = self.assembler.add(topic, stamp_ns(msg.header.stamp), msg)
        if result is None:
            return
        _, observation, reason = result
        self._observation, self._observed_at = observation, time.monotonic()
        self._waited = False
        self.tracker.observation(observation, _sent(info))
        timer = self.p['trigger'] == 'timer'
        self._bad = timer and observation is None  # answered at the next tick
        if observation is None:
            self.counts['refused_observations'] += 1
            self._warn(f'no command computed from an observation '
                       f'({self.counts["refused_observations"]} so far; safe behaviour '
                       f'{self.guard.behaviour}): {reason}')
            if not timer and self._controlling():
                self._fallback()
        elif self._stale and not timer:
            self._fallback()  # the first observation after a stale spell
        self._stale = self._stale and timer
        self._act_on_observation()  # before the transitions go out: they are not urgent
        self._flush()

    def _act_on_observation(self):
        """Observation trigger: act now if a command is due (a timer acts at its tick)."""
        if self.p['trigger'] == 'observation':
            self._act()

    def _controlling(self) -> bool:
        """Return whether the node commands the robot now (it has weights, is not done)."""
        return self.policy is not None and not self._done

    def _stale_spell(self):
        if not self._stale:
            self.counts['stale_spells'] += 1
            self.get_logger().error(
                f'no new observation for {self.p["stale_observation_timeout_s"]:g} s (stale '
                f'spell {self.counts["stale_spells"]}; safe behaviour {self.guard.behaviour})')
        self._stale = True

    def _on_tick(self):
        if self._done or self._observed_at is None:
            return
        stale = self._is_stale(self._observed_at)
        if self.policy is None:  # the first weights become active at an action
            if not (stale or self._bad):
                self._act()
            return
        if stale:
            self._stale_spell()
            self.counts['stale_ticks'] += 1
            self._fallback()
            return
        self._stale = False
        if self._bad:
            self._bad = False
            self._fallback()
        elif self.tracker.decision() is None:
            self.counts['missed_ticks'] += 1  # no new usable observation since the last
        else:
            self._act()

    def _is_stale(self, since: float) -> bool:
        """Return whether `since` (a time.monotonic()) is longer ago than the timeout."""
        now, timeout = time.monotonic(), self.p['stale_observation_timeout_s']
        stalled = now - self._timer_at > timeout
        self._timer_at = now
        # A timer this late means this process itself stalled: observations may be waiting
        # in its queue, so they are taken before anything is called stale.
        return not stalled and now - since > timeout

    def _watch(self):
        """Observation trigger: notice a stale spell (module docstring)."""
        # From the answer on, not the observation: that may have waited on purpose (for the
        # first weights, paced) before its answer.
        if (self._stale or not self._controlling() or self._answered_at is None
                or self.tracker.decision() is not None):  # none yet, or not answered yet
            self._timer_at = time.monotonic()
            return
        if self._is_stale(self._answered_at):
            self._stale_spell()

    def _fallback(self):
        """Send the safe behaviour's command (if any) instead of one computed by the policy."""
        command = self.guard.fallback()
        if command is not None:
            self._command.publish(command_message(command, self.label))
        self._answered_at = time.monotonic()
        self.chunks.flush('safe_behaviour')
        self.tracker.interrupt()
        self._flush()

    def _act(self):
        """Compute and send the command for the newest observation, if it is due."""
        decision = self.tracker.decision()
        if decision is None or decision.mode == DONE:
            self._done = self._done or decision is not None
            return
        if (self.p['pace_to_learner'] and decision.mode == COLLECT and decision.record
                and self.tracker.collected >= self._accept_until / self.p['pace_robots']):
            self._waited = True  # kept; the next learner status tries again
            return
        if decision.first:
            self.chunks.flush('episode_start')
        self._swap(decision)
        if self.policy is None:
            return
        start = time.perf_counter()
        action, called = self.chunks.next_action(self.policy, self._observation,
                                                 decision.mode == EVALUATE, self.generator)
        computed = time.perf_counter()
        physical, executed = self.guard.command(action)
        if physical is None:
            self._warn(f'the policy computed a non-finite action {action.tolist()} '
                       f'(weights v{self.version}); safe behaviour {self.guard.behaviour}')
            self._fallback()
            return
        self._command.publish(command_message(physical, self.label))
        self._answered_at = time.monotonic()
        if called:  # the later actions of a chunk need no inference
            self._inference.append(computed - start)
        if not self._waited:
            self._latency.append(time.monotonic() - self._observed_at)
        self.counts['commands'] += 1
        self.tracker.acted(decision, executed, self.version)
        self._flush()

    def _swap(self, decision):
        """Make parsed weights active if this is a safe point for them."""
        safe = self.chunks.boundary and (  # one weights version per action chunk
            self.policy is None or not decision.record or decision.first
            or (self.p['swap_at'] == 'tick' and decision.mode == COLLECT))
        candidate = self.weights.take() if safe else None
        if candidate is None:
            return
        self.policy, info = candidate
        self.version = info.version
        self.get_logger().info(f'weights version {info.version} (learner step {info.step}) '
                               'active')

    def _on_weights(self, msg):
        """Hand received weights to the parsing thread (the control path never parses)."""
        try:
            self.weights.receive(bytes_from_message(msg))
        except LayoutError as err:
            self.weights.refuse(err)

    def _on_status(self, msg):
        try:
            self._accept_until = float(json_from_message(msg)['accept_until'])
        except (ValueError, KeyError, TypeError) as err:
            self.counts['refused_status'] += 1
            self._warn(f'unreadable learner status: {err}')
            return
        self._act_on_observation()

    def _on_replay_status(self, msg):
        try:
            self._outbox_rows.acknowledge(json_from_message(msg))
        except ValueError as err:
            self.counts['refused_status'] += 1
            self._warn(f'unreadable replay status: {err}')

    def _on_event(self, msg, info):
        spec = self._episodes_spec
        try:
            text = getattr(msg, spec.field) if spec.field else msg
            if len(text) > MAX_JSON_CHARS:
                raise ValueError(f'{len(text)} characters, above the cap of {MAX_JSON_CHARS}')
            fields = json.loads(text)
            kind = fields[spec.event_key]
            number = int(fields['episode'])
            if kind == spec.end_value:
                steps = int(fields['steps'])
                if steps < 1:
                    raise ValueError(f'steps {steps}')
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            self.counts['refused_events'] += 1
            self._warn(f'unreadable episode event ({err}): {str(msg)[:200]}')
            return
        if kind == spec.start_value:
            self.tracker.start(number, _sent(info))
        elif kind == spec.end_value:
            self.chunks.flush('episode_end')
            self.tracker.end(number, steps, bool(fields.get(spec.terminal_key)), fields)
        if self.tracker.counts['resyncs'] > self._resyncs:
            self._resyncs = self.tracker.counts['resyncs']
            self.get_logger().warning(f'episode bookkeeping resynchronised ({self._resyncs} so '
                                      f'far): {self.tracker.problem}; recording resumes at an '
                                      'episode start')
        self._flush()
        self._act_on_observation()  # an end event can make the newest one final: never paced

    def _flush(self):
        """Publish the transitions and episode reports ready, once their topics have readers."""
        self._outbox_rows.send(self.tracker.rows)
        self._outbox_reports.send(self.tracker.reports)
        self.tracker.rows.clear()
        self.tracker.reports.clear()

    def destroy_node(self):
        """Stop the parsing thread, then destroy the node."""
        self.weights.close()
        super().destroy_node()


def main(argv=None):
    """Run the policy node until SIGINT or SIGTERM; return the exit status."""
    args = ['policy'] + list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog='policy', description=__doc__.strip().splitlines()[0],
        epilog=help_text(PARAMETERS, 'policy'),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(remove_ros_args(args)[1:])  # only --help: the rest are ROS arguments
    dump_stacks_on_sigusr1()
    stop = StopSignals()  # SIGINT and SIGTERM: startup.py says why not rclpy's handlers
    try:  # a refused start destroys its half-made node first (startup.py) and exits at once
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = construct(PolicyNode, stop)
    except (ValueError, OSError, ContractError, ParameterException) as err:
        print(f'policy: error: {err}', file=sys.stderr)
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
