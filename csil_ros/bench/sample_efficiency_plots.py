"""Learning-curve figure of one (task, demonstration count) cell of the sample-efficiency grid."""

from pathlib import Path

import matplotlib

matplotlib.use('Agg')  # files only
import matplotlib.pyplot as plt  # noqa: E402


def plot_cell(path: Path, task: str, demos: int, cells: dict) -> None:
    """Median and quartile band per method against env steps, BC's median level dashed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    bc_levels = []
    for method, cell in cells.items():
        steps = cell['env_steps']
        line, = ax.plot(steps, cell['median'], marker='o', markersize=3,
                        label=f'{method} (n={len(cell["seeds"])})')
        ax.fill_between(steps, cell['q25'], cell['q75'], color=line.get_color(), alpha=0.2)
        bc_levels.append(cell['bc_median'])
    if bc_levels:
        level = sum(bc_levels) / len(bc_levels)
        ax.axhline(level, color='black', linestyle='--', label=f'BC ({level:.2f})')
    ax.set_xlabel('environment steps')
    ax.set_ylabel('success rate' if task == 'push' else 'normalised return')
    ax.set_title(f'{task}, {demos} demonstrations: median and quartiles over seeds')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
