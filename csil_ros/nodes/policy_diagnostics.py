"""
The policy node's /diagnostics report: rates, latencies, counts and what is wrong, once a second.

A mixin of PolicyNode (csil_ros/nodes/policy_node.py), kept apart so that the node module holds
the control path; it reads the node's state and publishes one DiagnosticStatus.
"""

import time

from csil_ros.nodes.messages import diagnostics_message
from diagnostic_msgs.msg import DiagnosticStatus
import numpy as np


def _percentiles(samples):
    if not samples:
        return '', ''
    p50, p99 = np.percentile(np.asarray(samples) * 1e3, [50, 99])
    return f'{p50:.3f}', f'{p99:.3f}'


class PolicyDiagnostics:
    """The report of a PolicyNode; its timer calls _report()."""

    def _report(self):
        self._flush()  # what waited for a subscriber goes out once there is one
        now, commands = time.monotonic(), self.counts['commands']
        then, before = self._report_at
        self._report_at = (now, commands)
        rate = (commands - before) / max(now - then, 1e-9)
        inference, latency = _percentiles(self._inference), _percentiles(self._latency)
        self._inference, self._latency = [], []
        refused, refusal = self.weights.status()
        tracker, assembler = self.tracker, self.assembler
        silent = now - self._observed_at if self._observed_at is not None else None
        decision = tracker.decision()
        waiting = bool(decision and self._waited)
        done = self._done
        guard = self.guard.counts
        values = {
            'robot': self.p['robot_id'], 'trigger': self.p['trigger'],
            'achieved_rate_hz': f'{rate:.1f}', 'commands': commands,
            'inference_ms_p50': inference[0], 'inference_ms_p99': inference[1],
            'observation_to_command_ms_p50': latency[0],
            'observation_to_command_ms_p99': latency[1],
            'weights_version': self.version, 'weights_refused': refused,
            'last_weights_refusal': refusal,
            'refused_observations': self.counts['refused_observations'],
            'safe_behaviour': self.guard.behaviour, 'safe_commands': guard['safe_commands'],
            'stale': self._stale, 'stale_spells': self.counts['stale_spells'],
            'stale_ticks': self.counts['stale_ticks'],
            'clamped_commands': guard['clamped'], 'rate_limited_commands': guard['rate_limited'],
            'non_finite_actions': guard['non_finite_actions'],
            'interrupted_transitions': tracker.counts['dropped_interrupted'],
            'held_transitions': len(self._outbox_rows.held),
            'dropped_unread_transitions': self._outbox_rows.dropped,
            'republished_messages': assembler.counts['republished'],
            'stale_messages': assembler.counts['stale'],
            'missed_ticks': self.counts['missed_ticks'],
            'refused_events': self.counts['refused_events'],
            'refused_status': self.counts['refused_status'],
            'transitions': tracker.seq, 'collected_steps': tracker.collected,
            'waiting_for_learner': waiting,
            'accept_until': self._accept_until, 'anchored': tracker.anchored,
            'resyncs': tracker.counts['resyncs'],
            'anchor_retries': tracker.counts['anchor_retries'],
            'late_end_events': tracker.counts['late_end_events'],
            'late_end_mislabelled': tracker.counts['late_end_mislabelled'],
            'unrecorded_episodes': tracker.counts['unrecorded_episodes'],
            **self.chunks.diagnostics(),
            'done': done, **self._outbox_rows.diagnostics()}
        trouble = []
        if self._stale:
            trouble.append(f'stale: no new observation for {silent:.1f} s, safe behaviour '
                           f'{self.guard.behaviour}')
        bad = self.counts['refused_observations'] + guard['non_finite_actions']
        if bad > self._refused_before:
            trouble.append(f'{bad - self._refused_before} bad observations or actions '
                           f'answered with the safe behaviour ({self.guard.behaviour})')
        self._refused_before = bad
        if self.policy is None:
            trouble.append('no weights yet')
        if silent is None:
            trouble.append('no observation yet')
        elif (silent > self.p['stale_observation_timeout_s'] and not self._stale
              and not (waiting or done)):
            trouble.append(f'no observation for {silent:.1f} s')
        if not tracker.anchored:
            trouble.append('not recording: waiting for an episode start')
        level = (DiagnosticStatus.ERROR if self._stale
                 else DiagnosticStatus.WARN if trouble else DiagnosticStatus.OK)
        self._diagnostics.publish(diagnostics_message(
            self.get_clock().now().nanoseconds, f'{self.get_name()}: robot {self.p["robot_id"]}',
            level, '; '.join(trouble) or f'{rate:.1f} commands/s, weights v{self.version}',
            values))
