"""
Episodes and time alignment: where episodes start and end, and which sample each step reads.

Every action message is one control step, at the action's time. Each observation topic is read
as of that time by the contract's rule: 'hold' takes the latest sample at or before it, 'drop'
the same but only when no older than the tolerance, 'nearest' the closest one within the
tolerance on either side. The observation after the last action is read one control period
later (never past the episode's end). Steps before every topic has a sample, or after one stops,
are trimmed; an unreadable step in the middle of an episode rejects the episode, since the
transition chain (s, a, s', a') would otherwise jump over the gap.
"""

from dataclasses import dataclass, field
import json
import math

import numpy as np


@dataclass
class Stream:
    """One topic's samples on the contract's time base."""

    times: np.ndarray  # (N,) int64 ns, in receive order
    values: np.ndarray  # (N, d) float64 vectors; NaN rows where `bad` has a reason
    bad: dict = field(default_factory=dict)  # row -> why the message could not be vectorised

    def __post_init__(self):
        """Note whether the times are sorted, which decides how windows are cut."""
        self.sorted = bool(np.all(np.diff(self.times) >= 0))


@dataclass
class Window:
    """One episode's time span (ns); samples outside it are not used."""

    start: float  # first time that belongs to the episode (-inf: from the recording's start)
    end: float  # last time that belongs to it (inf: to the recording's end)
    terminal: bool  # the end event said the task reached a terminal state
    label: str  # how the report names it
    info: dict = field(default_factory=dict)  # the end event's fields, kept in the metadata


def _seconds(ns):
    return f'{ns / 1e9:.3f} s' if math.isfinite(ns) else ('start' if ns < 0 else 'end')


def parse_event(value, spec):
    """Return (event name, fields) from an episode event's field value (JSON text or message)."""
    if isinstance(value, str):
        try:
            fields = json.loads(value)
        except ValueError:
            fields = value.strip()
        if not isinstance(fields, dict):
            return str(fields), {}
        return str(fields.get(spec.event_key, '')), fields
    fields = {k: getattr(value, k) for k in (spec.event_key, spec.terminal_key)
              if hasattr(value, k)}
    return str(fields.get(spec.event_key, '')), fields


def event_windows(events, spec, notes):
    """Turn (time, name, fields) episode events into Windows; odd sequences go into notes."""
    windows, opened, ignored = [], None, 0
    for time, name, fields in events:
        if name == spec.start_value:
            if opened is not None:
                notes.append(f'{opened[1]} has no end event before the next start; it ends '
                             f'there and counts as truncated')
                windows.append(Window(opened[0], time - 1, False, opened[1]))
            opened = (time, f'episode {fields.get("episode", len(windows))} (start '
                            f'{_seconds(time)})')
        elif name == spec.end_value:
            if opened is None:
                label = f'episode {fields.get("episode", len(windows))} (end {_seconds(time)})'
                notes.append(f'{label} has an end event but no start; it is taken from the '
                             f"previous episode's end or the start of the recording")
                opened = (windows[-1].end + 1 if windows else -math.inf, label)
            terminal = bool(fields.get(spec.terminal_key, False)) if fields else False
            windows.append(Window(opened[0], time, terminal, opened[1], dict(fields)))
            opened = None
        else:
            ignored += 1
    if opened is not None:
        notes.append(f'{opened[1]} has no end event (the recording stops first); kept as '
                     f'truncated')
        windows.append(Window(opened[0], math.inf, False, opened[1]))
    if ignored:
        notes.append(f'{ignored} episode events were neither {spec.start_value!r} nor '
                     f'{spec.end_value!r} and were ignored')
    return windows


def flag_windows(times, flags):
    """Return one episode per stretch of time during which the flag is true."""
    windows, start = [], None
    for time, flag in zip(times, flags):
        if flag and start is None:
            start = time
        elif not flag and start is not None:
            windows.append(Window(start, time, False, f'episode (flag {_seconds(start)})'))
            start = None
    if start is not None:
        windows.append(Window(start, math.inf, False, f'episode (flag {_seconds(start)})'))
    return windows


def trigger_windows(times):
    """Return one episode per trigger message, lasting until the next one."""
    bounds = list(times) + [math.inf]
    return [Window(a, b - 1, False, f'episode (trigger {_seconds(a)})')
            for a, b in zip(bounds, bounds[1:])]


def gap_windows(action_times, gap_ns):
    """Split actions into episodes wherever two are further apart than the gap."""
    if len(action_times) == 0:
        return []
    cuts = np.nonzero(np.diff(action_times) > gap_ns)[0]
    firsts = [0] + list(cuts + 1)
    lasts = list(cuts) + [len(action_times) - 1]
    windows = []
    for number, (first, last) in enumerate(zip(firsts, lasts)):
        start = action_times[lasts[number - 1]] + 1 if number else -math.inf
        end = action_times[firsts[number + 1]] - 1 if number + 1 < len(firsts) else math.inf
        windows.append(Window(start, end, False,
                              f'episode {number} (actions from {_seconds(action_times[first])})'))
    return windows


def window_rows(stream, window):
    """Return the stream's row indices inside the window, in time order, or a problem text."""
    if stream.sorted:
        lo = np.searchsorted(stream.times, window.start, side='left')
        hi = np.searchsorted(stream.times, window.end, side='right')
        return np.arange(lo, hi), ''
    rows = np.nonzero((stream.times >= window.start) & (stream.times <= window.end))[0]
    back = np.nonzero(np.diff(stream.times[rows]) < 0)[0]
    if len(back):
        at = rows[back[0] + 1]
        return rows, (f'header stamps go backwards at {_seconds(stream.times[at])} (after '
                      f'{_seconds(stream.times[rows[back[0]]])}, in the order received)')
    return rows, ''


def align(times, queries, rule, tolerance_ns):
    """Return (index into `times`, valid mask) of the sample each query time reads."""
    if len(times) == 0:
        return np.zeros(len(queries), dtype=np.intp), np.zeros(len(queries), dtype=bool)
    before = np.searchsorted(times, queries, side='right') - 1
    if rule in ('hold', 'drop'):
        valid = before >= 0
        index = np.maximum(before, 0)
        if rule == 'drop':
            valid &= (queries - times[index]) <= tolerance_ns
        return index, valid
    after = np.minimum(before + 1, len(times) - 1)
    index = np.maximum(before, 0)
    gap_before = np.where(before >= 0, queries - times[index], np.inf)
    gap_after = np.abs(times[after] - queries)
    use_after = gap_after < gap_before
    index = np.where(use_after, after, index)
    return index, np.minimum(gap_before, gap_after) <= tolerance_ns


def usable_steps(valid):
    """
    Return (first, stop, hole) for the validity of the T + 1 observation times.

    Steps first..stop-1 are kept: their observations and next observations are all valid.
    `hole` is the first invalid time between valid ones (the episode cannot be used), else None.
    """
    good = np.nonzero(valid)[0]
    if len(good) < 2:
        return 0, 0, None
    first, last = int(good[0]), int(good[-1])
    holes = np.nonzero(~valid[first:last + 1])[0]
    return first, last, (first + int(holes[0]) if len(holes) else None)
