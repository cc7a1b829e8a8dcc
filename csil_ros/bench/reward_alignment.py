r"""
`csil-ros bench reward-alignment`: whether CSIL's reward orders episodes as the task does.

CSIL finetunes against r(s, a) = alpha (log q(a|s) - log p(a)) (seed Eq. 2), q = pi_BC at the
start and the refined reward model later. Finetuning can raise the task's score only as far as
a higher return of that reward means a better episode. From one reference-loop run folder of a
coherent method (config.yaml and checkpoint.pt: a `bench sample-efficiency` run, a `csil-ros
reference` run, or the start state of `bench first-updates`), this rolls out behaviours around
BC, scores each episode by the task (success, or the normalised return) and by its coherent
return (the sum of r over the episode) under pi_BC and, where the run refined it, under the
refined reward model, and says how far the two orders agree:

    csil-ros bench reward-alignment --run runs/hopper_d10/hopper/d10/csil/s0 --episodes 20 --json

Behaviours, each on the same env seeds (the run's evaluation seeds first, so pi_BC's first episodes
are the run's BC evaluation): pi_BC's mean action (the deployed policy), pi_BC sampled (how online
data is collected), pi_BC's mean plus Gaussian noise of each --noise std in the unit action, the
run's finetuned actor (after updates), the task's expert and the uniform random policy. Agreement:
Spearman's rank correlation of coherent return and task score, and on tasks with success the AUC
(the probability that a successful episode has the higher coherent return than a failed one; 0.5 is
no signal), over all episodes, over the episodes of pi_BC and its perturbations only (the states
finetuning starts from), and within each behaviour. Per behaviour also the median per-step reward
and how well pi_BC fits the actions taken (median |a - mode| against its median std): a confident
pi_BC that is wrong on the demonstrator's fresh states penalises the demonstrator. Writes
reward_alignment.json and reward_alignment.png (coherent return against task score, per reward
model) to --out (default: <run>/reward_alignment, so the run folder itself is left as it was).
"""

import argparse
import json
from pathlib import Path
import sys
import tempfile

from csil_ros.bench.sample_efficiency import normaliser
from csil_ros.bench.sample_efficiency_plots import label_axes, plt
from csil_ros.core import losses
from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.reference.loop import EVAL_SEED_OFFSET, load_config, ReferenceRun
from csil_ros.reference.rollouts import run_episode
import numpy as np
from sim_bridge.tasks import make_expert
import torch
from tqdm import tqdm

NEAR_BC = 'pi_BC'  # behaviours named with this prefix form the near-BC group


def average_ranks(values) -> np.ndarray:
    """Return 0-based ranks, ties sharing their average rank."""
    values = np.asarray(values, dtype=np.float64)
    ranks = np.empty(len(values))
    ranks[np.argsort(values, kind='stable')] = np.arange(len(values))
    _, group = np.unique(values, return_inverse=True)
    return (np.bincount(group, ranks) / np.bincount(group))[group]


# Two rank statistics by hand rather than scipy.stats: the pinned environment has no scipy,
# and 30 MB of wheels for spearmanr and mannwhitneyu is not worth it.
def spearman(x, y):
    """Return Spearman's rank correlation of x and y; None where either is constant."""
    rx, ry = average_ranks(x), average_ranks(y)
    if rx.std() == 0.0 or ry.std() == 0.0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


def auc(values, positive):
    """Return P(value of a positive > value of a negative), ties half (Mann-Whitney U / n+ n-)."""
    values, positive = np.asarray(values, dtype=np.float64), np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    u = average_ranks(values)[positive].sum() - n_pos * (n_pos - 1) / 2.0
    return float(u / (n_pos * n_neg))


def behaviours(learner, finetuned: bool, expert, noise_stds, seed: int) -> dict:
    """Return name -> (act(obs), reset(episode seed)); the random ones seeded by seed."""
    generator = torch.Generator(device=learner.device).manual_seed(seed)
    rng = np.random.default_rng(seed)
    dim = learner.action_dim

    def distribution(net, obs):
        with torch.no_grad():
            return net(torch.as_tensor(np.asarray(obs, dtype=np.float32), device=learner.device))

    def mean_of(net):
        return lambda obs: distribution(net, obs).mode().cpu().numpy()

    def noisy(std):
        mean = mean_of(learner.nets.reference)
        return lambda obs: np.clip(mean(obs) + rng.normal(0.0, std, dim), -1.0, 1.0)

    def nothing(episode_seed):
        return None

    acts = {f'{NEAR_BC} mean': (mean_of(learner.nets.reference), nothing),
            f'{NEAR_BC} sampled': (lambda obs: distribution(learner.nets.reference, obs)
                                   .rsample(generator).cpu().numpy(), nothing)}
    for std in noise_stds:
        acts[f'{NEAR_BC} mean + noise {std:g}'] = (noisy(std), nothing)
    if finetuned:
        acts['finetuned actor mean'] = (mean_of(learner.nets.actor), nothing)
    acts['expert'] = (expert.act, lambda s: expert.reset(np.random.default_rng(s)))
    acts['random'] = (lambda obs: rng.uniform(-1.0, 1.0, dim), nothing)
    return acts


def _steps(module, episode):
    """Return the episode's (observation, action) per step as tensors on module's device."""
    device = next(module.parameters()).device
    return (torch.as_tensor(episode['observations'][:-1], dtype=torch.float32, device=device),
            torch.as_tensor(episode['actions'], dtype=torch.float32, device=device))


def step_rewards(model, settings, episode) -> np.ndarray:
    """Return alpha (log q(a|s) - log p(a)) of each step of the episode under reward model q."""
    obs, action = _steps(model, episode)
    with torch.no_grad():
        reward = losses.coherent_reward(model(obs).log_prob(action), settings.prior_log_prob,
                                        settings.alpha)
    return reward.cpu().numpy()


def bc_fit(reference, episode) -> dict:
    """Return the median |a - pi_BC mode| and (Gaussian kinds) pi_BC's pre-tanh std per step."""
    obs, action = _steps(reference, episode)
    with torch.no_grad():
        dist = reference(obs)
        fit = {'action_error': float((action - dist.mode()).abs().median())}
        if hasattr(dist, 'scale'):  # flows have no single std
            fit['std'] = float(dist.scale.median())
    return fit


def reward_models(learner) -> dict:
    """Return name -> reward model: pi_BC, and the refined model where it moved from pi_BC."""
    models = {'pi_BC': learner.nets.reference}
    refined = learner.nets.reward_model
    if any(not torch.equal(p, q) for p, q in zip(refined.parameters(),
                                                 learner.nets.reference.parameters())):
        models['refined'] = refined
    return models


def agreement(rows, reward: str, success_task: bool) -> dict:
    """Return Spearman (and AUC on success tasks) over all episodes and the near-BC ones."""
    result = {}
    for group, chosen in (('all', rows), ('near_bc', [r for r in rows
                                                      if r['behaviour'].startswith(NEAR_BC)])):
        values = [r['coherent_return'][reward] for r in chosen]
        result[group] = {'episodes': len(chosen),
                         'spearman': spearman(values, [r['score'] for r in chosen])}
        if success_task:
            result[group]['auc'] = auc(values, [r['success'] for r in chosen])
    return result


def _within(rows, reward: str, success_task: bool) -> dict:
    values = [r['coherent_return'][reward] for r in rows]
    within = {'spearman': spearman(values, [r['score'] for r in rows])}
    if success_task:
        within['auc'] = auc(values, [r['success'] for r in rows])
    return within


def restored_run(run_dir: Path) -> ReferenceRun:
    """Return the run rebuilt from its config.yaml and checkpoint.pt, its files left alone."""
    config = load_config(str(run_dir / 'config.yaml'), {})
    if config.learner.policy.chunk != 1:
        raise ValueError(f'policy.chunk is {config.learner.policy.chunk}: the alignment scores '
                         'single-step actions (chunk 1)')
    config.demos = str(run_dir / 'demos.safetensors')  # the demonstrations the run used
    state = load_checkpoint(run_dir / 'checkpoint.pt')
    # A ReferenceRun writes its demonstrations and progress.json where it runs: a scratch folder.
    with tempfile.TemporaryDirectory() as scratch:
        experiment = ReferenceRun(config, Path(scratch), progress=False)
        experiment.restore(state)
    return experiment


def measure(run_dir: Path, episodes: int, noise_stds) -> dict:
    """Roll out every behaviour, score each episode both ways; return the report."""
    experiment = restored_run(run_dir)
    config = experiment.config
    learner = experiment.learner
    if learner.nets.reference is None:
        raise ValueError(f'{run_dir} is a {config.method} run before or without pi_BC as reward '
                         '(a coherent method after BC is needed: csil, csil_mlp, csil_no_refine)')
    updates = learner.counters['updates']
    models = reward_models(learner)
    score = normaliser(config.task)
    acts = behaviours(learner, updates > 0, make_expert(config.task, experiment.env),
                      noise_stds, config.seed)
    first_seed = EVAL_SEED_OFFSET + config.seed * 1000  # the run's evaluation episodes
    rows = []
    with tqdm(total=len(acts) * episodes, unit='episode', desc='reward alignment') as bar:
        for name, (act, reset) in acts.items():
            for index in range(episodes):
                reset(first_seed + index)
                episode, stats = run_episode(experiment.env, act, first_seed + index)
                rewards = {m: step_rewards(model, learner.settings, episode)
                           for m, model in models.items()}
                rows.append({'behaviour': name, 'seed': first_seed + index,
                             'return': stats['return'], 'success': stats['success'],
                             'length': stats['length'],
                             'score': score({'eval_return_mean': stats['return'],
                                             'eval_success_rate': float(stats['success'])}),
                             'coherent_return': {m: float(r.sum()) for m, r in rewards.items()},
                             'step_reward_median': {m: float(np.median(r))
                                                    for m, r in rewards.items()},
                             'bc_fit': bc_fit(learner.nets.reference, episode)})
                bar.update()
    summary = {}
    for name in acts:
        chosen = [r for r in rows if r['behaviour'] == name]
        summary[name] = {'score_mean': float(np.mean([r['score'] for r in chosen])),
                         'coherent_return_mean': {m: float(np.mean([r['coherent_return'][m]
                                                                    for r in chosen]))
                                                  for m in models},
                         'step_reward_median': {m: float(np.median([r['step_reward_median'][m]
                                                                    for r in chosen]))
                                                for m in models},
                         'bc_fit': {key: float(np.median([r['bc_fit'][key] for r in chosen]))
                                    for key in chosen[0]['bc_fit']},
                         'alignment': {m: _within(chosen, m, experiment.success_task)
                                       for m in models}}
    success_task = experiment.success_task
    return {'task': config.task, 'method': config.method, 'seed': config.seed,
            'demos': experiment.demos.num_episodes, 'updates': updates, 'run': str(run_dir),
            'episodes_per_behaviour': episodes, 'noise_stds': list(noise_stds),
            'success_task': success_task, 'behaviours': summary,
            'alignment': {m: agreement(rows, m, success_task) for m in models},
            'episodes': rows}


def plot(path: Path, report: dict) -> None:
    """Coherent return against task score, one panel per reward model, colour per behaviour."""
    models = list(report['alignment'])
    fig, axes = plt.subplots(1, len(models), figsize=(6.4 * len(models), 4.4), dpi=110,
                             squeeze=False)
    jitter = np.random.default_rng(0)  # spreads the 0/1 scores of a success task
    for ax, model in zip(axes[0], models):
        for name in report['behaviours']:
            chosen = [r for r in report['episodes'] if r['behaviour'] == name]
            y = np.array([r['score'] for r in chosen], dtype=np.float64)
            if report['success_task']:
                y = y + jitter.uniform(-0.08, 0.08, len(y))
            ax.scatter([r['coherent_return'][model] for r in chosen], y, s=14, alpha=0.6,
                       label=name)
        # Episodes off pi_BC's mode reach -1e4 while BC's own sit at +1e2 to +1e3.
        ax.set_xscale('symlog', linthresh=100.0)
        stats = report['alignment'][model]
        text = ', '.join(f'{group}: Spearman {_fmt(values["spearman"])}'
                         + (f', AUC {_fmt(values["auc"])}' if 'auc' in values else '')
                         for group, values in stats.items())
        ylabel = ('success (jittered)' if report['success_task'] else 'normalised return')
        title = (f'{report["task"]}, {report["demos"]} demos, seed {report["seed"]}, '
                 f'{report["updates"]} updates: reward {model}\n{text}')
        label_axes(ax, f'coherent return under {model}', ylabel, title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _fmt(value) -> str:
    return 'n/a' if value is None else f'{value:.2f}'


def main(argv=None) -> int:
    """Measure one run folder's reward alignment; print, write JSON and the figure."""
    parser = argparse.ArgumentParser(prog='csil-ros bench reward-alignment',
                                     description=__doc__.strip().splitlines()[0],
                                     epilog=__doc__.split('\n\n', 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--run', required=True,
                        help='a reference-loop run folder (config.yaml, checkpoint.pt)')
    parser.add_argument('--episodes', type=int, default=30, help='episodes per behaviour')
    parser.add_argument('--noise', nargs='*', type=float, default=[0.1, 0.3],
                        help='stds of the Gaussian noise added to pi_BC mean (unit action)')
    parser.add_argument('--out', default='',
                        help='output folder (default: <run>/reward_alignment)')
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    if args.episodes < 2 or any(std <= 0.0 for std in args.noise):
        parser.error('--episodes must be >= 2 and every --noise std > 0')
    run_dir = Path(args.run)
    out_dir = Path(args.out) if args.out else run_dir / 'reward_alignment'
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        report = measure(run_dir, args.episodes, args.noise)
    except (OSError, ValueError) as error:
        print(f'csil-ros bench reward-alignment: {error}', file=sys.stderr)
        return 2
    (out_dir / 'reward_alignment.json').write_text(json.dumps(report, indent=1))
    plot(out_dir / 'reward_alignment.png', report)
    for name, values in report['behaviours'].items():
        returns = ', '.join(f'{m} {v:.1f}' for m, v in values['coherent_return_mean'].items())
        fit = ', '.join(f'{key} {value:.3f}' for key, value in values['bc_fit'].items())
        within = ', '.join(f'{m} ' + ' '.join(f'{k} {_fmt(v)}' for k, v in stats.items())
                           for m, stats in values['alignment'].items())
        print(f'{name}: score {values["score_mean"]:.2f}, coherent return {returns}; '
              f'pi_BC per step (medians): {fit}; within: {within}')
    for model, stats in report['alignment'].items():
        print(f'reward {model}: ' + '; '.join(
            f'{group} Spearman {_fmt(v["spearman"])}'
            + (f' AUC {_fmt(v["auc"])}' if 'auc' in v else '') for group, v in stats.items()))
    print(out_dir / 'reward_alignment.png')
    if args.json:
        print(json.dumps({key: value for key, value in report.items() if key != 'episodes'}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
