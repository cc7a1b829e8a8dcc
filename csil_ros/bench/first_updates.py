r"""
`csil-ros bench first-updates`: what the first online updates do to a BC policy that works.

Adam's first step moves every actor parameter by the whole learning rate along the sign of
its gradient. From one start state, BC, critic pretraining and the BC-collected warm-up of the
task's experiment file in the reference loop (made once in <results>/<cell>/start/ and reused),
the first updates are run once per actor warmup (finetune.actor_warmup_updates, 0 = the
reference), collecting one step per update as a run does, and the actor is evaluated on the
run's fixed evaluation episodes after each count of updates:

    csil-ros bench first-updates --task hopper --demos 10 --seed 0 --warmups 0 1000 \
        --updates 1 3 10 30 100 300 1000 --results runs/first_updates --json

Collection restarts with the loop's seeded reset at each count, so the online replay differs
from an uninterrupted run's by a few partial episodes. Besides the score, each count records
the actor's KL to pi_BC and its parameter distance from BC, both after its last update.
Writes <results>/<task>_d<demos>_s<seed>/first_updates.json and first_updates.png (score
against updates, one line per warmup, BC's level dashed).
"""

import argparse
import copy
import json
from pathlib import Path
import sys

from csil_ros.bench.sample_efficiency_plots import plt, save_figure
from csil_ros.bench.sample_efficiency_runs import (learning_overrides, normaliser,
                                                   parse_override, record_settings,
                                                   reference_config, SettingsMismatch)
from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.stop_request import RunStopped
from csil_ros.reference.loop import ReferenceRun, run
from sim_bridge.tasks import SUCCESS_TASKS
import torch

NO_PERIODIC = 10 ** 12  # eval_every / checkpoint_every: only the evaluation at each count
KL_BATCH = 1024  # online observations of the KL estimate


def start_overrides(overrides) -> list:
    """Return what a start state is made with: every override but the runner's experiment.*."""
    kind = [f'learner.policy.kind={value}' for section, name, value in overrides
            if (section, name) == ('learner', 'policy.kind')]
    return sorted(learning_overrides(overrides) + kind)


@torch.no_grad()
def distance_from_bc(learner) -> dict:
    """
    Return the actor's Monte Carlo KL(pi || pi_BC), nats, and its parameter distance from BC.

    The KL is estimated on KL_BATCH online observations and actions drawn by fixed generators,
    so two warmups' actors are compared on the same states.
    """
    batch = learner.online_replay.sample(KL_BATCH, torch.Generator().manual_seed(0))
    dist = learner.nets.actor(batch.observation)
    action = dist.rsample(torch.Generator(device=learner.device).manual_seed(1))
    kl = (dist.log_prob(action) - learner.nets.reference(batch.observation).log_prob(action))
    distance = sum(float(((p - q) ** 2).sum()) for p, q in zip(
        learner.nets.actor.parameters(), learner.nets.reference.parameters())) ** 0.5
    return {'actor_kl': float(kl.mean()), 'parameter_distance': distance}


def start_state(task: str, demos: int, seed: int, start_dir: Path, overrides=()):
    """Return the config of the start state, made in start_dir if it is not there yet."""
    config = reference_config(task, 'csil', demos, seed, 0, start_dir, overrides)
    warm_up = config.learner.replay.min_online_transitions
    if warm_up < 2:
        raise ValueError(f'min_online_transitions is {warm_up}: the start state needs at least '
                         'one BC-collected transition before the first update')
    config.env_steps = warm_up - 1  # every collected step before the first update
    config.eval_every = config.checkpoint_every = NO_PERIODIC
    run(config, start_dir, resume=True, progress=False)
    return config


def first_updates(config, start_dir: Path, warmup: int, counts: list, score) -> dict:
    """Run the first max(counts) updates with one actor warmup; return the scores per count."""
    config = copy.deepcopy(config)
    config.learner.finetune.actor_warmup_updates = warmup
    run_dir = start_dir.parent / f'warmup_{warmup}'
    run_dir.mkdir(exist_ok=True)
    experiment = ReferenceRun(config, run_dir, progress=False)
    experiment.restore(load_checkpoint(start_dir / 'checkpoint.pt'))
    start, rows = experiment.env_steps, []
    for count in counts:
        experiment.config.env_steps = start + count
        experiment.train()  # ends with an evaluation at its last step
        row = experiment.history[-1]
        rows.append({'updates': row['updates'], 'score': score(row),
                     'return_mean': row['eval_return_mean'],
                     'returns': row['evaluation']['returns'],
                     **distance_from_bc(experiment.learner)})
        print(f'warmup {warmup}: {row["updates"]} updates: score {rows[-1]["score"]:.2f} '
              f'(return {row["eval_return_mean"]:.0f}, KL to BC {rows[-1]["actor_kl"]:.3f} '
              f'nats, parameter distance {rows[-1]["parameter_distance"]:.3f})', flush=True)
    return {'warmup': warmup, 'rows': rows, 'lowest_score': min(r['score'] for r in rows)}


def plot(path: Path, report: dict, overrides=()) -> None:
    """Score against updates (log axis), one line per warmup, BC's level dashed."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for result in report['warmups']:
        rows = result['rows']
        label = ('no warmup (reference)' if result['warmup'] == 0 else
                 f'warmup {result["warmup"]} updates')
        ax.plot([r['updates'] for r in rows], [r['score'] for r in rows], marker='o',
                label=label)
    ax.axhline(report['bc_score'], color='k', linestyle='--', label='BC')
    ax.set_xscale('log')
    save_figure(fig, ax, path, 'actor updates from BC',
                'success rate' if report['task'] in SUCCESS_TASKS else 'normalised return',
                f'{report["task"]}, {report["demos"]} demos, seed {report["seed"]}: the first '
                f'updates, {report["eval_episodes"]} evaluation episodes', overrides)


def main(argv=None) -> int:
    """Make (or reuse) the start state, run the first updates per warmup, report and plot."""
    parser = argparse.ArgumentParser(prog='csil-ros bench first-updates',
                                     description=__doc__.strip().splitlines()[0],
                                     epilog=__doc__.split('\n\n', 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--task', default='push')
    parser.add_argument('--demos', type=int, default=10)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--warmups', nargs='+', type=int, default=[0, 1000],
                        help='finetune.actor_warmup_updates values (0: the reference)')
    parser.add_argument('--updates', nargs='+', type=int, default=[1, 3, 10, 30, 100, 300, 1000],
                        help='evaluate after this many updates')
    parser.add_argument('--results', default='runs/first_updates')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        type=parse_override, metavar='SECTION.NAME=VALUE',
                        help='override a parameter of the experiment file (repeatable); a '
                        'folder made with other overrides is refused')
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    if sorted(set(args.updates)) != args.updates or args.updates[0] < 1:
        parser.error('--updates must be increasing counts >= 1')
    if min(args.warmups) < 0:
        parser.error('--warmups must be >= 0')
    if any((section, name) == ('learner', 'method') for section, name, _ in args.overrides):
        parser.error('the bench runs CSIL (its actor has a pi_BC to move from): no learner.method')
    cell = Path(args.results) / f'{args.task}_d{args.demos}_s{args.seed}'
    start_dir = cell / 'start'
    try:
        settings = record_settings(cell, start_overrides(args.overrides), no_run=False)
        config = start_state(args.task, args.demos, args.seed, start_dir, args.overrides)
        score = normaliser(args.task)
        bc = json.loads((start_dir / 'progress.json').read_text())['bc']
        report = {'task': args.task, 'demos': args.demos, 'seed': args.seed,
                  'eval_episodes': config.eval_episodes,
                  'bc_score': score({'eval_return_mean': bc['return_mean'],
                                     'eval_success_rate': bc['success_rate']}),
                  'warmups': [first_updates(config, start_dir, w, args.updates, score)
                              for w in args.warmups]}
    except RunStopped as stopped:
        print(f'csil-ros bench first-updates: {stopped}', file=sys.stderr)
        return stopped.exit_code
    except (OSError, ValueError, SettingsMismatch) as error:
        print(f'csil-ros bench first-updates: {error}', file=sys.stderr)
        return 2
    except FloatingPointError as error:  # a learner that diverged: nothing to compare
        print(f'csil-ros bench first-updates: {error}', file=sys.stderr)
        return 1
    (cell / 'first_updates.json').write_text(json.dumps(report, indent=1))
    plot(cell / 'first_updates.png', report, settings)
    print(f'BC {report["bc_score"]:.2f}; lowest score at the evaluated counts: '
          + ', '.join(f'warmup {r["warmup"]} {r["lowest_score"]:.2f}' for r in report['warmups'])
          + f'\n{cell / "first_updates.png"}')
    if args.json:
        print(json.dumps(report))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
