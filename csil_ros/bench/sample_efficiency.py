"""
`csil-ros bench sample-efficiency`: methods x policy kinds x tasks x demos x seeds, resumable.

Each cell runs through the ROS node suite in lockstep (`--transport ros`, the experiment
runner with the task's `config/experiment_<task>.yaml`) or the single-process reference loop
(`--transport reference`, the same learner without transport). A finished run (its
summary.json says complete) is never rerun, so the command can be stopped and restarted at
will; results go to one folder:

    <results>/<task>/d<demos>/<label>/s<seed>/   one run folder each
    <results>/aggregate.json                     every cell's curves, summary and per-seed scores
    <results>/results.md                         the table of final scores per task and demos
    <results>/<task>_d<demos>.png                learning curves: median and quartiles per label
    <results>/<task>_by_demos.png                final scores by demonstration count (2 or more)
    <results>/settings.json                      the --set overrides every run here was made with

A folder holds runs of one setting: its first run records the overrides that change what a run
learns (all but the runner's own `experiment.*` and `learner.policy.kind`, which names the
run's folder instead), a run with others is refused, and the figures, results.md and the
aggregate name them, so a variant's results are never read as the defaults'.

One run (its parameters, either transport, its rows) is made by `sample_efficiency_runs`.

`--merge AGGREGATE ...` adds the seeds of earlier batches' aggregate.json files (their
`per_seed` scores) to this folder's cells, so a cell whose seeds were run in several sessions is
summarised and plotted over all of them (`sample_efficiency_merge`); the cell lists them as
`merged_seeds`.

`--no-run` runs nothing and aggregates what is there: finished runs, and for unfinished
reference-loop runs the evaluations so far (their progress.json), so hours-long locomotion
runs can be looked at while they go; such cells list `unfinished_seeds`. Reference-loop runs
that were stopped and resumed in online collection (the resume starts a fresh episode, so the
run is not the uninterrupted one) are listed per cell in `resumed_seeds` ({seed, at_steps}),
counted in results.md and in the learning-curve figures' legends.

A run whose learner diverges (a non-finite loss) does not stop the grid, in either transport
(through the node suite the learner node leaves learner/diverged.json and exits 1): its
folder gets a diverged.json with the error, the grid goes on, and the run is listed under
`diverged` in the aggregate and below the table in results.md; it is not rerun (the learner is
deterministic under its seed) until that file is removed.

The label is the method, with `-<kind>` appended when the run's policy kind is not the method's
own (hetstat; mlp for csil_mlp): `--policy-kinds hetstat flow` runs csil/ and csil-flow/. The
kind comes from `--policy-kinds`, else from the experiment file and `--set
learner.policy.kind=...`; either way one label is one (method, kind), and a finished run folder
whose final policy is of another kind is an error, never a result.

BC is the deployed starting point: its level is each run's first evaluation (weights version
1, before any update), so it needs no runs of its own. Scores are success rates (the arm tasks) or
normalised returns (R - R_random) / (R_expert - R_random) with the recorded returns of
sim_bridge/experts/<task>.json. Summaries per cell, over seeds: the final evaluation's median
and quartiles, and the paper's "highest 25th percentile during learning" (the maximum over
evaluations of the across-seed 25th percentile). Compute per cell: the median over seeds of
the wall seconds per 100k collected steps once updates run (wall_s_per_100k_env_steps).
"""

import argparse
import json
from pathlib import Path
import sys

from csil_ros.bench.sample_efficiency_merge import load_merged, MergeError, seed_record
from csil_ros.bench.sample_efficiency_plots import plot_by_demos, plot_cell, seed_notes
from csil_ros.bench.sample_efficiency_runs import (check_reference_overrides,
                                                   experiment_sections, learning_overrides,
                                                   load_rows, normaliser, OverrideNotApplied,
                                                   parse_override, record_settings,
                                                   run_reference, run_ros, SettingsMismatch)
from csil_ros.core.config import learner_config_from_dict, POLICY_KINDS
from csil_ros.core.serialization import policy_info
from csil_ros.core.stop_request import RunStopped
import numpy as np
from sim_bridge.tasks import DEFAULT_TASK

METHODS = ('csil', 'sqil', 'csil_mlp', 'csil_no_refine')
DIVERGED = 'diverged.json'  # a run folder's marker: its learner diverged (record_divergence)


def policy_kind(method: str, learner: dict) -> str:
    """Return the policy kind `method` trains with a learner section (csil_mlp forces mlp)."""
    policy = dict(learner.get('policy') or {})
    return learner_config_from_dict({'method': method, 'policy': policy}).policy.kind


def run_label(method: str, kind: str) -> str:
    """Return a run's results name: the method, with -<kind> unless kind is the method's own."""
    return method if kind == policy_kind(method, {}) else f'{method}-{kind}'


def grid_runs(methods, kinds, learner: dict) -> list:
    """
    Return the (label, method, kind) runs of one task, each (method, actual kind) once.

    kinds None: the kind of the learner section (the experiment file with its overrides).
    csil_mlp trains the MLP policy whatever the kind asked, so it appears once.
    """
    runs = {}
    for method in methods:
        for kind in kinds or [None]:
            section = learner if kind is None else {**learner, 'policy': {
                **(learner.get('policy') or {}), 'kind': kind}}
            actual = policy_kind(method, section)
            runs.setdefault(run_label(method, actual), (method, actual))
    return [(label, method, kind) for label, (method, kind) in runs.items()]


def finished(run_dir: Path, kind: str) -> bool:
    """Return whether run_dir holds a complete run; one of another policy kind is an error."""
    summary = run_dir / 'summary.json'
    if not (summary.is_file() and json.loads(summary.read_text()).get('complete')):
        return False
    policy = run_dir / 'policy.safetensors'
    found = policy_info(policy.read_bytes()).config.kind if policy.is_file() else None
    if found != kind:
        raise ValueError(f'{run_dir} is a finished run of policy kind {found!r}, not {kind!r}: '
                         'move it away or choose another --results folder')
    return True


def wall_per_100k_env_steps(rows: list):
    """
    Return a run's wall seconds per 100k collected steps once updates run, or None.

    The slope of wall time over environment steps between the first and the last evaluation
    after the first update (one update per step from there, evaluations included): what 100k
    steps of finetuning cost on the machine that ran it. BC and critic pretraining are not in it.
    """
    timed = [row for row in rows if row.get('wall_s') is not None and row.get('updates', 0) >= 1]
    if len(timed) < 2 or timed[-1]['env_steps'] == timed[0]['env_steps']:
        return None
    seconds = float(timed[-1]['wall_s']) - float(timed[0]['wall_s'])
    return 1e5 * seconds / (timed[-1]['env_steps'] - timed[0]['env_steps'])


def cell_summary(curves: dict) -> dict:
    """Summarise one (task, demos, method) cell: {seed: [(steps, score)]} over seeds."""
    steps = sorted(set.intersection(*({s for s, _ in c} for c in curves.values())))
    table = np.array([[dict(c)[s] for s in steps] for c in curves.values()])
    q25, median, q75 = np.percentile(table, [25, 50, 75], axis=0)
    return {'seeds': sorted(curves), 'env_steps': steps, 'median': median.tolist(),
            'q25': q25.tolist(), 'q75': q75.tolist(),
            'bc_median': float(np.median(table[:, 0])),
            'final_median': float(median[-1]), 'final_q25': float(q25[-1]),
            'final_q75': float(q75[-1]), 'highest_q25': float(q25.max())}


def results_table(cells: list, diverged: list = (), overrides: list = ()) -> str:
    """Return the cells as a Markdown table of final scores, then the runs that diverged."""
    lines = ['Made with ' + ' '.join(f'--set {o}' for o in overrides), ''] if overrides else []
    lines += ['| task | demos | method | seeds | BC | final median (IQR) | at steps | '
              'highest 25th pct | wall per 100k steps |', '|' + ' --- |' * 9]
    for cell in cells:
        notes = seed_notes(cell)
        seeds = f'{len(cell["seeds"])}' + (f' ({", ".join(notes)})' if notes else '')
        wall = cell['wall_s_per_100k_env_steps']
        lines.append(
            f'| {cell["task"]} | {cell["demos"]} | {cell["label"]} | {seeds} | '
            f'{cell["bc_median"]:.2f} | {cell["final_median"]:.2f} ({cell["final_q25"]:.2f}-'
            f'{cell["final_q75"]:.2f}) | {cell["env_steps"][-1]} | {cell["highest_q25"]:.2f} | '
            + (f'{wall / 3600:.2f} h |' if wall is not None else '- |'))
    if diverged:
        lines += ['', 'Runs that diverged (not in the table):', '']
        lines += [f'- {run["task"]} d{run["demos"]} {run["label"]} seed {run["seed"]}: '
                  f'{run["error"]}' for run in diverged]
    return '\n'.join(lines) + '\n'


def record_divergence(run_dir: Path, where: dict, error: FloatingPointError) -> dict:
    """
    Mark a run whose learner diverged (non-finite loss) so the grid goes on without it.

    The learner is deterministic under its seed, so rerunning would diverge again: the marker
    keeps the run out of later invocations until it is removed, and it is reported, not hidden.
    """
    record = {'error': str(error)}
    (run_dir / DIVERGED).write_text(json.dumps(record))
    print(f'{where["task"]} d{where["demos"]} {where["label"]} seed {where["seed"]} diverged: '
          f'{error}; recorded in {run_dir / DIVERGED} (remove it to rerun)', flush=True)
    return {**where, **record}


def run_cell(args, runner, results: Path, where: dict, kind: str, overrides: list,
             aggregate: dict) -> tuple:
    """
    Run (or read) one cell's seeds in results; return ({seed: record}, unfinished seeds).

    A record (`sample_efficiency_merge.seed_record`) is what `seed_records` reads back from an
    aggregate: the seed's scores, its wall per 100k steps and the steps it was resumed at.
    """
    score = normaliser(where['task'])
    records, unfinished = {}, []
    for seed in args.seeds:
        run_dir = results / where['task'] / f'd{where["demos"]}' / where['label'] / f's{seed}'
        here = {**where, 'seed': seed}
        if (run_dir / DIVERGED).is_file():
            aggregate['diverged'].append({**here, **json.loads((run_dir / DIVERGED).read_text())})
            continue
        if finished(run_dir, kind):
            rows, resumes = load_rows(run_dir)
        elif args.no_run:
            if not (run_dir / 'progress.json').is_file():
                continue
            rows, resumes = load_rows(run_dir, 'progress.json')
            unfinished.append(seed)
        else:
            print(f'running {where["task"]} d{where["demos"]} {where["label"]} seed {seed} ...',
                  flush=True)
            try:
                rows, resumes = runner(where['task'], where['method'], where['demos'], seed,
                                       args.env_steps, run_dir, overrides)
            except FloatingPointError as error:
                aggregate['diverged'].append(record_divergence(run_dir, here, error))
                continue
        records[seed] = seed_record([(row['env_steps'], score(row)) for row in rows],
                                    wall_per_100k_env_steps(rows), resumes, str(results))
    return records, unfinished


def summarise_cell(records: dict, kind: str, unfinished: list, merged_seeds: list) -> dict:
    """Return one cell of the aggregate from its seeds' records (this folder's and merged)."""
    known = [r['wall_s_per_100k_env_steps'] for r in records.values()
             if r['wall_s_per_100k_env_steps'] is not None]
    return {'policy_kind': kind,
            **cell_summary({seed: r['scores'] for seed, r in records.items()}),
            'unfinished_seeds': unfinished,
            'resumed_seeds': [{'seed': seed, 'at_steps': r['resumed_at_steps']}
                              for seed, r in sorted(records.items()) if r['resumed_at_steps']],
            'merged_seeds': merged_seeds,
            'wall_s_per_100k_env_steps': float(np.median(known)) if known else None,
            'per_seed': {str(seed): {'scores': r['scores'],
                                     'wall_s_per_100k_env_steps': r['wall_s_per_100k_env_steps'],
                                     'source': r['source']}
                         for seed, r in sorted(records.items())}}


def refuse_seeds_in_both(where: dict, seeds, merged: dict, results: Path) -> None:
    """Raise MergeError if a seed of this folder's cell is also one merged from elsewhere."""
    both = sorted(set(seeds) & set(merged))
    if both:
        raise MergeError(f'{where["task"]} d{where["demos"]} {where["label"]}: seeds {both} are '
                         f'both in {results} and in --merge {merged[both[0]]["source"]}')


def run_grid(args) -> dict:
    """Run (with --no-run: only read) every cell of the grid, plot each, return the aggregate."""
    results = Path(args.results)
    runner = run_ros if args.transport == 'ros' else run_reference
    if args.transport == 'reference':  # refused before anything runs
        check_reference_overrides(args.overrides)
    settings = record_settings(results, learning_overrides(args.overrides), args.no_run)
    aggregate = {'transport': args.transport, 'overrides': settings, 'cells': [],
                 'diverged': [], 'merged_from': [str(path) for path in args.merge]}
    plans = {task: grid_runs(args.methods, args.policy_kinds,
                             experiment_sections(task, args.overrides)['learner'])
             for task in args.tasks}
    wanted = {(task, demos, label) for task, runs in plans.items() for demos in args.demos
              for label, _, _ in runs}
    earlier = load_merged(args.merge, args.transport, settings, wanted.__contains__)
    for task, runs in plans.items():
        for demos in args.demos:
            cells = {}
            for label, method, kind in runs:
                where = {'task': task, 'demos': demos, 'label': label, 'method': method}
                merged = earlier.get((task, demos, label), {})
                if not args.no_run:  # refused before running, not after
                    refuse_seeds_in_both(where, args.seeds, merged, results)
                records, unfinished = run_cell(
                    args, runner, results, where, kind,
                    [*args.overrides, ('learner', 'policy.kind', kind)], aggregate)
                refuse_seeds_in_both(where, records, merged, results)
                records.update(merged)
                if not records:
                    continue
                cell = cells[label] = summarise_cell(records, kind, unfinished, sorted(merged))
                aggregate['cells'].append({'task': task, 'demos': demos, 'method': method,
                                           'label': label, **cell})
                wall = cell['wall_s_per_100k_env_steps']
                print(f'{task} d{demos} {label}: BC {cell["bc_median"]:.2f} -> final median '
                      f'{cell["final_median"]:.2f} (IQR {cell["final_q25"]:.2f}-'
                      f'{cell["final_q75"]:.2f}), highest 25th pct {cell["highest_q25"]:.2f}'
                      + (f', {wall / 3600:.2f} h per 100k steps' if wall is not None else '')
                      + (f', seeds {sorted(merged)} merged' if merged else '')
                      + (f', seeds {unfinished} unfinished' if unfinished else ''), flush=True)
            if cells:
                plot_cell(results / f'{task}_d{demos}.png', task, demos, cells, settings)
        mine = [cell for cell in aggregate['cells'] if cell['task'] == task]
        if len({cell['demos'] for cell in mine}) > 1:
            plot_by_demos(results / f'{task}_by_demos.png', task, mine, settings)
    return aggregate


def main(argv=None) -> int:
    """Run (or resume) the grid, aggregate, plot; --json prints the aggregate last."""
    parser = argparse.ArgumentParser(prog='csil-ros bench sample-efficiency',
                                     description=__doc__.strip().splitlines()[0],
                                     epilog=__doc__.split('\n\n', 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', nargs='+', default=[DEFAULT_TASK])
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=METHODS)
    parser.add_argument('--policy-kinds', nargs='+', choices=POLICY_KINDS,
                        help='policy classes (learner.policy.kind) per method (default: the '
                        'kind of the experiment file)')
    parser.add_argument('--demos', nargs='+', type=int, default=[10])
    parser.add_argument('--seeds', nargs='+', type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument('--env-steps', type=int, default=0,
                        help="collected steps per run (0: the experiment file's budget)")
    parser.add_argument('--transport', choices=('ros', 'reference'), default='ros')
    parser.add_argument('--results', default='runs/sample_efficiency')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        type=parse_override, metavar='SECTION.NAME=VALUE',
                        help='override a parameter of the experiment file, e.g. '
                        'learner.bc.steps=2000 (repeatable)')
    parser.add_argument('--no-run', action='store_true',
                        help='run nothing: aggregate and plot the finished runs and the '
                        'evaluations so far of unfinished ones (their seeds are listed as '
                        'unfinished_seeds; a cell is cut to the steps all its seeds reached)')
    parser.add_argument('--merge', nargs='+', default=[], type=Path, metavar='AGGREGATE',
                        help="earlier batches' aggregate.json files (e.g. under "
                        "csil_ros/docs/): their seeds join the cells of this folder's runs")
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    try:
        aggregate = run_grid(args)
    except RunStopped as stopped:
        print(f'csil-ros bench sample-efficiency: {stopped}', file=sys.stderr)
        return stopped.exit_code
    except (SettingsMismatch, MergeError, OverrideNotApplied) as mismatch:
        print(f'csil-ros bench sample-efficiency: {mismatch}', file=sys.stderr)
        return 2
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    (results / 'aggregate.json').write_text(json.dumps(aggregate, indent=1))
    (results / 'results.md').write_text(results_table(
        aggregate['cells'], aggregate['diverged'], aggregate['overrides']))
    if args.json:
        print(json.dumps(aggregate))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
