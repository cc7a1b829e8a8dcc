"""
What an import kept, dropped and noticed: stored in the data set's metadata and printed at the end.

Nothing is dropped silently: every rejected episode, trimmed step, unused command, clipped action
value and damaged file has a line here, with the reason.
"""

from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Report:
    """The import's account of itself."""

    bags: list = field(default_factory=list)  # per bag: path, kind, messages decoded per topic
    rejected: list = field(default_factory=list)  # episodes left out: bag, episode, reason
    trimmed: Counter = field(default_factory=Counter)  # reason -> steps cut at episode ends
    outside: int = 0  # action messages that fell in no episode
    clipped: int = 0  # action values beyond the bounds, saturated to +-1
    notes: list = field(default_factory=list)  # odd but harmless findings, per bag
    damage: list = field(default_factory=list)  # problems of damaged files (--salvage)
    kept: list = field(default_factory=list)  # per kept episode: bag, label, steps, flags

    def reject(self, bag, episode, reason, steps):
        """Record an episode that is left out, and why."""
        self.rejected.append({'bag': str(bag), 'episode': episode, 'reason': reason,
                              'steps': int(steps)})

    def as_dict(self):
        """Return a JSON-serialisable form for the data set's metadata."""
        return {'bags': self.bags, 'rejected_episodes': self.rejected,
                'trimmed_steps': dict(self.trimmed), 'actions_outside_episodes': self.outside,
                'clipped_action_values': self.clipped, 'notes': self.notes,
                'damage': self.damage}


def _range_lines(labels, values, unit=''):
    low, high = values.min(axis=0), values.max(axis=0)
    width = max(len(label) for label in labels)
    return [f'    {label:<{width}}  {lo:>11.4g} .. {hi:<11.4g}{unit}'
            for label, lo, hi in zip(labels, low, high)]


def summary(report, data, labels, action_labels, output):
    """Return the end-of-import text: totals, per-dimension ranges, what was dropped and why."""
    terminal = int(data.terminal.sum())
    lines = [f'wrote {output}: {data.num_episodes} episodes, {len(data.observation)} '
             f'transitions ({terminal} episodes terminal, {data.num_episodes - terminal} '
             f'truncated) from {len(report.bags)} bag(s)',
             '',
             f'  observation ({data.obs_dim} values), min .. max:']
    lines += _range_lines(labels, np.concatenate((data.observation, data.next_observation)))
    lines += ['', f'  action ({data.action_dim} values, scaled to [-1, 1]), min .. max:']
    lines += _range_lines(action_labels, data.action)
    lines += ['', '  messages read:']
    for bag in report.bags:
        counts = ', '.join(f'{topic} {count}' for topic, count in bag['decoded'].items())
        lines.append(f'    {bag["path"]} ({bag["kind"]}): {counts}')
    dropped = dropped_lines(report)
    lines += ['', '  dropped or changed:'] + (dropped or ['    nothing'])
    if report.notes:
        lines += ['', '  notes:'] + [f'    {note}' for note in report.notes]
    return '\n'.join(lines)


def dropped_lines(report):
    """Return one line per kind of thing that did not make it into the data set."""
    lines = [f'    {r["bag"]}: {r["episode"]} ({r["steps"]} steps) rejected: {r["reason"]}'
             for r in report.rejected]
    lines += [f'    {steps} steps trimmed: {reason}' for reason, steps in report.trimmed.items()]
    if report.outside:
        lines.append(f'    {report.outside} action messages fell outside every episode')
    if report.clipped:
        lines.append(f'    {report.clipped} action values were outside the bounds and were '
                     f'clipped to [-1, 1]')
    lines += [f'    damaged: {problem}' for problem in report.damage]
    return lines
