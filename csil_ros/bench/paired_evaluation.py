r"""
`csil-ros bench paired-eval`: pi_BC against the finetuned actor on the same many episodes.

A run's own evaluations are 20 episodes per point, so one success rate is +-0.11 and a
difference of two is noisier still. From one run folder of a coherent method, a reference-loop
run's (config.yaml and checkpoint.pt, as `bench reward-alignment` takes) or a node-suite run's
(`csil-ros experiment`, `bench sample-efficiency --transport ros`: config.yaml and
learner/checkpoint.pt, bench/node_run.py), this rolls out the frozen pi_BC and the run's actor,
both deterministic (their modes), on the same --episodes env seeds (a reference-loop run's
evaluation seeds: the start states of its BC and last evaluations; a node-suite run, whose
evaluations meet the bridge's next start states, gets the seeds a reference-loop run of its
seed would evaluate on), and reports
both scores, their paired difference with a bootstrap 95 % interval, and on tasks with
success the discordant pairs (episodes only one of the two solves) with the two-sided
exact sign-test p-value:

    csil-ros bench paired-eval --run runs/push_d10/push/d10/csil/s0 --episodes 200 --json

Several --run folders (with --out) are evaluated in turn, each into its own subfolder, and
summary.png shows every run's difference with its interval, one row each.

Where the task has episode parameters (push: the goal's offset from the puck at the reset),
the episodes are also split into quartiles of the parameters' distance to the nearest
demonstration's, so a change of score can be read as near to or far from what was
demonstrated: CSIL's reward returns to the prior away from the demonstrations (seed Sec. 2),
so it can only guide where they are. The episodes run as one batch (one policy call per step
for all of them); a batched matrix product rounds differently from the run's one-observation
calls, and push's contacts amplify that, so an episode need not end as in the run's own
evaluation, only as often. Writes paired_evaluation.json (every episode) and
paired_evaluation.png to --out (default: <run>/paired_evaluation).
"""

import argparse
from collections import Counter
import json
from math import comb
from pathlib import Path
import sys

from csil_ros.bench.node_run import node_parameters, restored_node_run
from csil_ros.bench.reward_alignment import restored_run
from csil_ros.bench.sample_efficiency_plots import label_axes, plt
from csil_ros.bench.sample_efficiency_runs import normaliser
from csil_ros.reference.loop import EVAL_SEED_OFFSET
import numpy as np
from sim_bridge.tasks import episode_parameters, make_task
import torch

BOOTSTRAP_RESAMPLES = 2000
POLICIES = ('pi_BC', 'finetuned')


@torch.no_grad()
def batched_rollouts(task: str, policy, seeds) -> list:
    """
    Roll out the policy's mode on one env per seed, stepping all live ones together.

    Returns per seed: return, success at the last step, length, the reset observation.
    """
    envs = [make_task(task) for _ in seeds]
    obs = np.stack([env.reset(seed=int(seed))[0] for env, seed in zip(envs, seeds)])
    first = obs.copy()
    totals, lengths = np.zeros(len(envs)), np.zeros(len(envs), dtype=int)
    success = np.zeros(len(envs), dtype=bool)
    live = np.ones(len(envs), dtype=bool)
    while live.any():
        index = np.flatnonzero(live)
        actions = policy(torch.as_tensor(obs[index])).mode().numpy()
        for i, action in zip(index, actions):
            obs[i], reward, terminated, truncated, info = envs[i].step(action)
            totals[i] += float(reward)
            lengths[i] += 1
            if terminated or truncated:
                live[i] = False
                success[i] = bool(info.get('success', False))
    return [{'return': float(r), 'success': bool(s), 'length': int(n), 'reset': o}
            for r, s, n, o in zip(totals, success, lengths, first)]


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact binomial p-value of wins against losses at 1/2 (ties dropped)."""
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(comb(n, k) for k in range(min(wins, losses) + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def bootstrap_interval(differences, seed: int = 0) -> list:
    """Return the 2.5 and 97.5 percentiles of the mean of resampled paired differences."""
    rng = np.random.default_rng(seed)
    differences = np.asarray(differences, dtype=np.float64)
    picks = rng.integers(0, len(differences), (BOOTSTRAP_RESAMPLES, len(differences)))
    return np.percentile(differences[picks].mean(axis=1), [2.5, 97.5]).tolist()


def nearest_demo_distances(task: str, demos, resets) -> np.ndarray:
    """Distance of each reset's episode parameters to the nearest demonstration's, or None."""
    obs = np.asarray(demos.observation)
    starts = np.flatnonzero(np.diff(demos.episode_index, prepend=-1) != 0)
    demo_params = [episode_parameters(task, obs[i]) for i in starts]
    if demo_params[0] is None:
        return None
    demo_params = np.stack(demo_params)
    params = np.stack([episode_parameters(task, o) for o in resets])
    return np.linalg.norm(params[:, None, :] - demo_params[None], axis=2).min(axis=1)


def by_quartile(distances, scores: dict) -> list:
    """Mean score per policy within each quartile of the nearest-demonstration distance."""
    edges = np.quantile(distances, [0.0, 0.25, 0.5, 0.75, 1.0])
    rows = []
    for q, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
        inside = (distances >= low) & ((distances < high) | (q == 3))
        rows.append({'distance_low': float(low), 'distance_high': float(high),
                     'episodes': int(inside.sum()),
                     **{name: float(np.mean(values[inside])) for name, values in scores.items()}})
    return rows


def measure(run_dir: Path, episodes: int) -> dict:
    """Roll out pi_BC and the actor on the same seeds; return the paired report."""
    experiment = restored_node_run(run_dir) if node_parameters(run_dir) else restored_run(run_dir)
    config, learner = experiment.config, experiment.learner
    if learner.nets.reference is None:
        raise ValueError(f'{run_dir} is a {config.method} run without pi_BC (a coherent method '
                         'after BC is needed: csil, csil_mlp, csil_no_refine)')
    seeds = EVAL_SEED_OFFSET + config.seed * 1000 + np.arange(episodes)
    score = normaliser(config.task)
    success_task = experiment.success_task
    nets = {'pi_BC': learner.nets.reference, 'finetuned': learner.nets.actor}
    rollouts = {name: batched_rollouts(config.task, net, seeds) for name, net in nets.items()}
    scores = {name: np.array([score({'eval_return_mean': r['return'],
                                     'eval_success_rate': float(r['success'])}) for r in rows])
              for name, rows in rollouts.items()}
    difference = scores['finetuned'] - scores['pi_BC']
    report = {'task': config.task, 'method': config.method, 'seed': config.seed,
              'demos': experiment.demos.num_episodes, 'updates': learner.counters['updates'],
              'run': str(run_dir), 'episodes': episodes, 'success_task': success_task,
              'score': {name: float(values.mean()) for name, values in scores.items()},
              'difference': float(difference.mean()),
              'difference_95': bootstrap_interval(difference, config.seed)}
    if success_task:
        change = Counter(np.sign(difference).astype(int).tolist())
        report.update(fixed=change[1], broken=change[-1],
                      sign_test_p=sign_test(change[1], change[-1]))
    distances = nearest_demo_distances(
        config.task, experiment.demos, [r['reset'] for r in rollouts['pi_BC']])
    report['by_demo_distance'] = None if distances is None else by_quartile(distances, scores)
    report['per_episode'] = [
        {'seed': int(seed), **{name: float(scores[name][i]) for name in POLICIES},
         'nearest_demo_distance': None if distances is None else float(distances[i])}
        for i, seed in enumerate(seeds)]
    return report


def plot(path: Path, report: dict) -> None:
    """Scores of both policies overall and per nearest-demonstration quartile."""
    groups = [('all', report['episodes'], report['score'])]
    for row in report['by_demo_distance'] or []:
        groups.append((f'{row["distance_low"]:.3f}-\n{row["distance_high"]:.3f}',
                       row['episodes'], row))
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=110)
    x = np.arange(len(groups))
    for offset, name in ((-0.2, 'pi_BC'), (0.2, 'finetuned')):
        ax.bar(x + offset, [g[2][name] for g in groups], width=0.4, label=name)
    ax.set_xticks(x, [f'{label}\n(n={n})' for label, n, _ in groups])
    ylabel = 'success rate' if report['success_task'] else 'normalised return'
    low, high = report['difference_95']
    title = (f'{report["task"]}, {report["demos"]} demos, seed {report["seed"]}, '
             f'{report["updates"]} updates: finetuned - pi_BC = {report["difference"]:+.3f} '
             f'[{low:+.3f}, {high:+.3f}]')
    xlabel = ("episodes by distance of their parameters to the nearest demonstration's"
              if report['by_demo_distance'] else 'all episodes')
    label_axes(ax, xlabel, ylabel, title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_runs(path: Path, reports: list, labels: list) -> None:
    """One row per run: the paired difference and its bootstrap 95 % interval."""
    # Wider with longer run labels, so that the axis keeps about 4.5 inches beside them.
    width = 4.5 + 0.07 * max(len(label) for label in labels)
    fig, ax = plt.subplots(figsize=(width, 1.2 + 0.42 * len(reports)), dpi=110)
    y = np.arange(len(reports))[::-1]
    differences = [r['difference'] for r in reports]
    intervals = np.array([r['difference_95'] for r in reports]).T
    ax.errorbar(differences, y, xerr=[differences - intervals[0], intervals[1] - differences],
                fmt='o', capsize=3)
    ax.axvline(0.0, color='grey', linewidth=0.8)
    ax.set_yticks(y, labels)
    unit = 'success rate' if reports[0]['success_task'] else 'normalised return'
    # One series: the axis label says what the points and bars are, so no legend can hide one.
    label_axes(ax, f'finetuned - pi_BC, {unit}, with its 95 % bootstrap interval\n'
               f'({reports[0]["episodes"]} paired episodes per run)', '',
               f'median difference {np.median(differences):+.3f} over {len(reports)} runs',
               legend=False)
    fig.tight_layout()
    fig.savefig(path, bbox_inches='tight')  # long run labels must not push the axis label out
    plt.close(fig)


def run_label(run_dir: Path) -> str:
    """Name a run folder by its last five parts (results folder/task/dN/method/sK)."""
    return '/'.join(run_dir.absolute().parts[-5:])  # not resolved: a linked folder's own name


def print_report(report: dict) -> None:
    """Print one run's scores, difference, sign test and distance split."""
    low, high = report['difference_95']
    print(f'{report["run"]}: {report["task"]} seed {report["seed"]}, {report["updates"]} '
          f'updates, {report["episodes"]} episodes: pi_BC {report["score"]["pi_BC"]:.3f}, '
          f'finetuned {report["score"]["finetuned"]:.3f}, difference '
          f'{report["difference"]:+.3f} (95 % bootstrap {low:+.3f} to {high:+.3f})')
    if report['success_task']:
        print(f'  fixed {report["fixed"]}, broken {report["broken"]} episodes: sign test '
              f'p = {report["sign_test_p"]:.3g}')
    for row in report['by_demo_distance'] or []:
        print(f'  nearest demonstration {row["distance_low"]:.3f}-{row["distance_high"]:.3f}: '
              f'{row["episodes"]} episodes, pi_BC {row["pi_BC"]:.2f}, '
              f'finetuned {row["finetuned"]:.2f}')


def main(argv=None) -> int:
    """Evaluate each run folder's pi_BC and actor on the same episodes; print, write files."""
    parser = argparse.ArgumentParser(prog='csil-ros bench paired-eval',
                                     description=__doc__.strip().splitlines()[0],
                                     epilog=__doc__.split('\n\n', 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--run', required=True, nargs='+',
                        help='run folders: reference-loop (config.yaml, checkpoint.pt) or '
                             'node-suite (config.yaml, learner/checkpoint.pt)')
    parser.add_argument('--episodes', type=int, default=200,
                        help="episodes per policy (at most 1000: the run's evaluation seeds)")
    parser.add_argument('--out', default='',
                        help='output folder (default with one run: <run>/paired_evaluation; '
                             'several runs need it: a subfolder each, summary.{json,png})')
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    if not 4 <= args.episodes <= 1000:
        parser.error('--episodes must be in [4, 1000]')
    if len(args.run) > 1 and not args.out:
        parser.error('several --run folders need --out')
    runs = [Path(run) for run in args.run]
    reports, labels = [], [run_label(run) for run in runs]
    for index, run_dir in enumerate(runs):
        out_dir = (Path(args.out) if len(runs) == 1 else
                   Path(args.out) / f'{index:02d}_{labels[index].replace("/", "_")}') \
            if args.out else run_dir / 'paired_evaluation'
        try:
            report = measure(run_dir, args.episodes)
            out_dir.mkdir(parents=True, exist_ok=True)
        except (OSError, ValueError) as error:
            print(f'csil-ros bench paired-eval: {error}', file=sys.stderr)
            return 2
        (out_dir / 'paired_evaluation.json').write_text(json.dumps(report, indent=1))
        plot(out_dir / 'paired_evaluation.png', report)
        print_report(report)
        print(f'  {out_dir / "paired_evaluation.png"}')
        reports.append({k: v for k, v in report.items() if k != 'per_episode'})
    result = reports[0]
    if len(runs) > 1:
        result = {'runs': reports,
                  'median_difference': float(np.median([r['difference'] for r in reports]))}
        (Path(args.out) / 'summary.json').write_text(json.dumps(result, indent=1))
        plot_runs(Path(args.out) / 'summary.png', reports, labels)
        print(f'median difference {result["median_difference"]:+.3f} over {len(runs)} runs: '
              f'{Path(args.out) / "summary.png"}')
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
