"""Learning-curve figure of one (task, demonstration count) cell of the sample-efficiency grid."""

from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use('Agg')  # files only
import matplotlib.pyplot as plt  # noqa: E402


def plot_cell(path: Path, task: str, demos: int, cells: dict) -> None:
    """
    Median and quartile band per label against env steps, BC's median level dashed.

    One BC level per policy kind (cell['policy_kind']): each kind has its own BC policy. The
    legend counts a cell's seeds and, of them, the unfinished runs (`--no-run` aggregates).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    bc_levels = defaultdict(list)
    for label, cell in cells.items():
        steps = cell['env_steps']
        unfinished = len(cell.get('unfinished_seeds', []))
        count = f'n={len(cell["seeds"])}' + (f', {unfinished} unfinished' if unfinished else '')
        line, = ax.plot(steps, cell['median'], marker='o', markersize=3,
                        label=f'{label} ({count})')
        ax.fill_between(steps, cell['q25'], cell['q75'], color=line.get_color(), alpha=0.2)
        bc_levels[cell.get('policy_kind')].append(cell['bc_median'])
    styles = ['--', ':', '-.', (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 3))]
    for (kind, levels), style in zip(sorted(bc_levels.items(), key=str), styles):
        level = sum(levels) / len(levels)
        name = f'BC {kind}' if len(bc_levels) > 1 else 'BC'
        ax.axhline(level, color='black', linestyle=style, label=f'{name} ({level:.2f})')
    ax.set_xlabel('environment steps')
    ax.set_ylabel('success rate' if task == 'push' else 'normalised return')
    ax.set_title(f'{task}, {demos} demonstrations: median and quartiles over seeds')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
