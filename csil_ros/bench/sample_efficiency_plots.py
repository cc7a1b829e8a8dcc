"""Figures of the sample-efficiency grid: learning curves per cell, final scores by demos."""

from collections import defaultdict
from pathlib import Path
import textwrap

import matplotlib

matplotlib.use('Agg')  # files only
import matplotlib.pyplot as plt  # noqa: E402
from sim_bridge.tasks import SUCCESS_TASKS  # noqa: E402


def seed_notes(cell: dict) -> list:
    """Return what a cell's seed count must say: how many are unfinished, resumed, merged."""
    counted = (('unfinished_seeds', 'unfinished'), ('resumed_seeds', 'resumed'),
               ('merged_seeds', 'from earlier batches'))
    return [f'{len(cell[key])} {word}' for key, word in counted if cell.get(key)]


def label_axes(ax, xlabel: str, ylabel: str, title: str, overrides=(), legend=True) -> None:
    """Label, grid and (unless ``legend`` is false) legend ``ax``; overrides go below the title."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if overrides:
        title += '\n' + textwrap.fill('with ' + ', '.join(overrides), 90)
    ax.set_title(title, fontsize=10 if overrides else None)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(loc='best', fontsize=8)


def save_figure(fig, ax, path: Path, xlabel: str, ylabel: str, title: str, overrides=()) -> None:
    """Label ``ax`` (label_axes), write ``fig`` to ``path`` (its folder made) and close it."""
    label_axes(ax, xlabel, ylabel, title, overrides)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def plot_cell(path: Path, task: str, demos: int, cells: dict, overrides=()) -> None:
    """
    Median and quartile band per label against env steps, BC's median level dashed.

    One BC level per policy kind (cell['policy_kind']): each kind has its own BC policy. The
    legend counts a cell's seeds and, of them, the unfinished runs (`--no-run` aggregates) and
    the resumed ones (a resume starts a fresh episode: not the uninterrupted run).
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    bc_levels = defaultdict(list)
    for label, cell in cells.items():
        steps = cell['env_steps']
        count = ', '.join([f'n={len(cell["seeds"])}'] + seed_notes(cell))
        line, = ax.plot(steps, cell['median'], marker='o', markersize=3,
                        label=f'{label} ({count})')
        ax.fill_between(steps, cell['q25'], cell['q75'], color=line.get_color(), alpha=0.2)
        bc_levels[cell.get('policy_kind')].append(cell['bc_median'])
    styles = ['--', ':', '-.', (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 3))]
    for (kind, levels), style in zip(sorted(bc_levels.items(), key=str), styles):
        level = sum(levels) / len(levels)
        name = f'BC {kind}' if len(bc_levels) > 1 else 'BC'
        ax.axhline(level, color='black', linestyle=style, label=f'{name} ({level:.2f})')
    save_figure(fig, ax, path, 'environment steps',
                'success rate' if task in SUCCESS_TASKS else 'normalised return',
                f'{task}, {demos} demonstrations: median and quartiles over seeds', overrides)


def plot_by_demos(path: Path, task: str, cells: list, overrides=()) -> None:
    """
    Plot final median and quartiles per label against demonstrations, BC's median dashed.

    ``cells`` are one task's aggregate cells over two or more demonstration counts; each tick
    names the collected steps its cells ended at, since budgets may differ between counts.
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    counts = sorted({cell['demos'] for cell in cells})
    position = {demos: index for index, demos in enumerate(counts)}
    labels = sorted({cell['label'] for cell in cells})
    width = 0.3 / max(len(labels), 1)
    bc = defaultdict(list)
    for offset, label in enumerate(labels):
        mine = sorted((cell for cell in cells if cell['label'] == label), key=lambda c: c['demos'])
        x = [position[cell['demos']] + (offset - (len(labels) - 1) / 2) * width for cell in mine]
        median = [cell['final_median'] for cell in mine]
        errors = [[m - cell['final_q25'] for m, cell in zip(median, mine)],
                  [cell['final_q75'] - m for m, cell in zip(median, mine)]]
        seeds = '/'.join(str(len(cell['seeds'])) for cell in mine)
        ax.errorbar(x, median, yerr=errors, marker='o', capsize=3, linewidth=1,
                    label=f'{label} (seeds {seeds})')
        for cell in mine:
            bc[cell['demos']].append(cell['bc_median'])
    bc_x = [position[demos] for demos in sorted(bc)]
    bc_y = [sum(levels) / len(levels) for _, levels in sorted(bc.items())]
    ax.plot(bc_x, bc_y, color='black', linestyle='--', marker='_', markersize=14, label='BC')
    ends = {demos: sorted({cell['env_steps'][-1] for cell in cells if cell['demos'] == demos})
            for demos in counts}
    ax.set_xticks(range(len(counts)),
                  [f'{demos}\n' + ', '.join(f'{end / 1000:g}k' for end in ends[demos]) + ' steps'
                   for demos in counts])
    save_figure(fig, ax, path, 'demonstrations (and collected steps at the final evaluation)',
                'final success rate' if task in SUCCESS_TASKS else 'final normalised return',
                f'{task}: final score, median and quartiles over seeds', overrides)
