"""Run-folder outputs of an experiment: progress and metrics files, the learning-curve PNG."""

import csv
import json
from pathlib import Path

from csil_ros.core.checkpoint import replace_file
import matplotlib

matplotlib.use('Agg')  # files only: no display on robots' learning machines or in CI
import matplotlib.pyplot as plt  # noqa: E402

CSV_FIELDS = ('env_steps', 'updates', 'wall_s', 'eval_return_mean', 'eval_return_std',
              'eval_success_rate', 'policy_version')


class PretrainLog:
    """pretrain.csv: phase, step and the loss metrics of Phases 1 and 2 as they are logged."""

    def __init__(self, path: Path, keep: dict = None):
        # A resumed run keeps the rows of what its checkpoint holds, {phase: first step not
        # kept, None for all of it}, and drops the rest: the steps it does again.
        kept = []
        if keep and path.is_file():
            with open(path, newline='') as handle:
                kept = [row for row in csv.DictReader(handle) if row['phase'] in keep and
                        (keep[row['phase']] is None or int(row['step']) < keep[row['phase']])]
        self._handle = open(path, 'w', newline='')
        self._writer = None
        for row in kept:
            self.writer(row['phase'])(row['step'], row)

    def writer(self, phase: str):
        """Return an on_metrics(step, metrics) callback that appends rows for phase."""
        def write(step, metrics):
            row = {'phase': phase, 'step': step, **metrics}
            if self._writer is None:
                # Both phases' metric names, so one header serves the whole file; BC logs
                # bc_flow_matching instead of bc_mse and bc_nll for the flow-matching kinds.
                names = ['bc_mse', 'bc_nll', 'bc_flow_matching', 'sq_bellman_error', 'q_mean',
                         'target_mean', 'critic_action_grad_norm', 'reward_mean']
                self._writer = csv.DictWriter(self._handle, ['phase', 'step'] + names,
                                              extrasaction='ignore')
                self._writer.writeheader()
            self._writer.writerow(row)
            self._handle.flush()
        return write

    def close(self):
        """Close the file."""
        self._handle.close()


def write_metrics(run_dir: Path, history: list, summary: dict) -> None:
    """Write metrics.csv (one row per evaluation) and metrics.json (summary and rows)."""
    with open(run_dir / 'metrics.csv', 'w', newline='') as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS, extrasaction='ignore')
        writer.writeheader()
        writer.writerows(history)
    with open(run_dir / 'metrics.json', 'w') as handle:
        json.dump({**summary, 'evaluations': history}, handle, indent=2)


def write_progress(run_dir: Path, bc_level: dict, history: list, env_steps_budget: int,
                   resumed_at=()) -> None:
    """
    Write progress.json: BC's level, the evaluations so far and the resumes, atomically.

    Long runs (hours per locomotion seed here) can be looked at, and aggregated by `csil-ros
    bench sample-efficiency --no-run`, before metrics.json exists.
    """
    replace_file(run_dir / 'progress.json', json.dumps(
        {'env_steps_budget': env_steps_budget, 'bc': bc_level, 'evaluations': history,
         'resumed_at_steps': list(resumed_at)}).encode())


def plot_learning_curve(path: Path, history: list, bc_level: dict, title: str,
                        success_task: bool, updates_start: int = 0) -> None:
    """
    Plot evaluation score against environment steps with the BC policy's level drawn in.

    updates_start (environment steps collected before the first update) is marked, so that the
    warm-up, where the BC policy only collects, is not read as learning.
    """
    key = 'eval_success_rate' if success_task else 'eval_return_mean'
    label = 'success rate' if success_task else 'return'
    steps = [row['env_steps'] for row in history]
    values = [row[key] for row in history]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    ax.plot(steps, values, marker='o', label='finetuned policy (deterministic)')
    if not success_task:
        low = [row['eval_return_mean'] - row['eval_return_std'] for row in history]
        high = [row['eval_return_mean'] + row['eval_return_std'] for row in history]
        ax.fill_between(steps, low, high, alpha=0.2)
    bc_value = bc_level['success_rate' if success_task else 'return_mean']
    ax.axhline(bc_value, color='tab:red', linestyle='--', label=f'BC policy ({bc_value:.2f})')
    if updates_start:
        ax.axvline(updates_start, color='grey', linestyle=':', label='updates start')
    ax.set_xlabel('environment steps')
    ax.set_ylabel(f'evaluation {label}')
    if success_task:
        ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc='lower right')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
