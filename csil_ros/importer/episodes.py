"""
One episode window -> (T + 1 observations, T actions, terminal flag), or a reason it is rejected.

Rejections (no actions, stamps going backwards, a gap in the middle, NaN or inf values, overlap
with data lost to damage, too short) cost only that episode; the report says which and why.
"""

import math

from csil_ros.contract.schema import MessageFeature
from csil_ros.importer import align
import numpy as np


class _Rejected(Exception):
    """An episode that cannot be used; the text is the reason for the report."""


def _span(ns):
    return f'{ns / 1e9:.3f} s' if math.isfinite(ns) else ('the start' if ns < 0 else 'the end')


def _json_safe(fields):
    return {str(k): v if isinstance(v, (str, int, float, bool, type(None))) else str(v)
            for k, v in fields.items()}


def _first_bad(values, labels, times, stream_rows, streams_bad):
    """Describe the first non-finite value: which dimension, when, and why if known."""
    row, column = (int(x[0]) for x in np.nonzero(~np.isfinite(values)))
    reason = streams_bad.get(stream_rows[row]) if stream_rows is not None else None
    what = f'a message that could not be read ({reason})' if reason else 'a NaN or inf value'
    return f'{what} in {labels[column]} at {times[row] / 1e9:.3f} s'


class _Builder:
    def __init__(self, contract, compiled, streams, action, lost):
        self.contract, self.compiled, self.streams, self.lost = contract, compiled, streams, lost
        self.action = action
        self.dt = 1e9 / contract.control_rate_hz
        self.rules = {}  # topic -> (rule, tolerance ns): every feature of a topic agrees
        for feature in contract.observation:
            if isinstance(feature, MessageFeature):
                self.rules[feature.topic] = (feature.rule, feature.tolerance_s * 1e9)
        self.trimmed = {}

    def _observations(self, window, queries):
        """Align every observation topic; return columns, validity, source rows per topic."""
        valid = np.ones(len(queries), dtype=bool)
        columns, sources, topic_valid = {}, {}, {}
        for topic in self.compiled.observation_topics:
            stream = self.streams[topic]
            rows, problem = align.window_rows(stream, window)
            if problem:
                raise _Rejected(f'{topic}: {problem}')
            index, ok = align.align(stream.times[rows], queries, *self.rules[topic])
            picked = rows[index] if len(rows) else np.zeros(len(queries), dtype=np.intp)
            columns[topic] = (stream.values[picked] if len(rows)
                              else np.full((len(queries), stream.values.shape[1]), np.nan))
            sources[topic], topic_valid[topic] = picked, ok
            valid &= ok
        return columns, sources, topic_valid, valid

    def build(self, window):
        rows, problem = align.window_rows(self.action, window)
        if problem:
            raise _Rejected(f'{self.contract.action.topic}: {problem}')
        if len(rows) == 0:
            raise _Rejected(f'it has no action messages on {self.contract.action.topic}')
        times = self.action.times[rows]
        # The episode's data reach one control period beyond its first and last action.
        for start, end in self.lost:
            if start <= times[-1] + self.dt and end >= times[0] - self.dt:
                raise _Rejected(f'it overlaps data lost to damage ({_span(start)} .. '
                                f'{_span(end)}); skipped')
        queries = np.append(times, min(times[-1] + self.dt, window.end)).astype(np.float64)
        columns, sources, topic_valid, valid = self._observations(window, queries)
        first, stop, hole = align.usable_steps(valid)
        if hole is not None:
            topic = next(t for t, ok in topic_valid.items() if not ok[hole])
            rule, tolerance = self.rules[topic]
            raise _Rejected(f'{topic} has no usable sample for step {hole} at '
                            f'{queries[hole] / 1e9:.3f} s, in the middle of the episode '
                            f'({rule} rule, tolerance {tolerance / 1e9:g} s)')
        if stop - first < 1:
            raise _Rejected('no two consecutive observations could be formed (an observation '
                            'topic has no sample in it)')
        self._count_trim(first, len(rows) - stop)
        if stop - first < self.contract.episodes.min_steps:
            raise _Rejected(f'only {stop - first} usable steps (min_steps is '
                            f'{self.contract.episodes.min_steps})')
        keep = slice(first, stop + 1)
        observations = self.compiled.assemble({t: c[keep] for t, c in columns.items()})
        physical = self.action.values[rows[first:stop]]
        self._check_finite(observations, physical, queries[keep], sources, keep, rows[first:stop])
        return observations, physical, stop == len(rows), stop - first

    def _count_trim(self, leading, trailing):
        if leading:
            reason = 'at episode starts, before every observation topic had a sample'
            self.trimmed[reason] = self.trimmed.get(reason, 0) + leading
        if trailing:
            reason = 'at episode ends, after an observation topic had no usable sample'
            self.trimmed[reason] = self.trimmed.get(reason, 0) + trailing

    def _check_finite(self, observations, physical, times, sources, keep, action_rows):
        if not np.all(np.isfinite(physical)):
            raise _Rejected(_first_bad(physical, self.compiled.action.labels, times, action_rows,
                                       self.action.bad))
        if np.all(np.isfinite(observations)):
            return
        bad_column = int(np.nonzero(~np.isfinite(observations).all(axis=0))[0][0])
        label = self.compiled.labels[bad_column]
        topic = next((t for t in sources if label.split('/')[0] in
                      self.compiled.observation_topics[t].slices), None)
        rows = sources[topic][keep] if topic else None
        raise _Rejected(_first_bad(observations, self.compiled.labels, times, rows,
                                   self.streams[topic].bad if topic else {}))


def build_episodes(contract, compiled, streams, action, windows, lost, bag_path, report):
    """
    Return the episodes of one bag that pass every check; record the others in `report`.

    `streams` maps each observation topic to its Stream, `action` is the action topic's.
    """
    builder = _Builder(contract, compiled, streams, action, lost)
    episodes = []
    inside = np.zeros(len(builder.action.times), dtype=bool)
    for window in windows:
        rows, _ = align.window_rows(builder.action, window)
        inside[rows] = True
        try:
            observations, physical, complete, steps = builder.build(window)
        except _Rejected as err:
            report.reject(bag_path, window.label, str(err), len(rows))
            continue
        bounds = contract.bounds
        unit = 2.0 * (physical - bounds.low) / np.subtract(bounds.high, bounds.low) - 1.0
        report.clipped += int(np.sum(np.abs(unit) > 1.0 + 1e-9))
        terminal = bool(window.terminal and complete)
        episodes.append({'observations': observations, 'actions': compiled.unit_action(physical),
                         'terminal': terminal, 'truncated': not terminal})
        report.kept.append({'bag': str(bag_path), 'episode': window.label, 'steps': steps,
                            'terminal': terminal, 'event': _json_safe(window.info)})
    report.outside += int(np.sum(~inside))
    for reason, steps in builder.trimmed.items():
        report.trimmed[reason] += steps
    return episodes
