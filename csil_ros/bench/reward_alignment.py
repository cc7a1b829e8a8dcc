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
are the run's BC evaluation): pi_BC's mode (tanh of its mean for the tanh-Gaussian kinds: the
deployed policy), pi_BC sampled (how the BC-collected warm-up gathers data), pi_BC's mode plus
Gaussian noise of each --noise std in the unit action, the run's finetuned actor's mode (after
updates), the task's expert (where it has one) and the uniform random policy. Agreement: Spearman's
rank correlation of coherent return and task score (also of the per-step mean reward, since on
tasks that end early the length alone ties a sum to the return), and on tasks with success the AUC
(the probability that a successful episode has the higher coherent return than a failed one; 0.5 is
no signal) with the mean coherent return of successes and failures, over all episodes, over the
episodes of pi_BC and its perturbations only (the states finetuning starts from), and within each
behaviour. Per behaviour also how well pi_BC fits the actions taken (median |a - mode| against
pi_BC's median action std there): a confident pi_BC that is wrong on the demonstrator's fresh
states penalises the demonstrator. And how its episodes end (sim_bridge.tasks.episode_outcome:
on push success, reached the goal and left it, pushed but missed, puck not moved; on the
locomotion tasks fell or ran to the time limit), so a finetuned actor's change of score can be
read as which failures it fixed or added. The run is rebuilt on the CPU. Writes
reward_alignment.json (every episode) and reward_alignment.png (coherent return against task
score, per reward model) to --out (default: <run>/reward_alignment, the only thing the run folder
gains).
"""

import argparse
from collections import Counter
import json
from pathlib import Path
import sys
import tempfile
import zlib

from csil_ros.bench.sample_efficiency_plots import label_axes, plt
from csil_ros.bench.sample_efficiency_runs import normaliser
from csil_ros.core import losses
from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.reference.loop import EVAL_SEED_OFFSET, load_config, ReferenceRun
from csil_ros.reference.rollouts import run_episode
import numpy as np
from sim_bridge.tasks import episode_outcome, expert_generator, make_expert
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
    """
    Return name -> (act(obs), reset(episode seed)).

    Each random behaviour draws from its own generator, reseeded from (seed, its episode seed)
    at every episode, so an episode does not depend on which other behaviours ran before it.
    """
    dim, device = learner.action_dim, learner.device
    generator = torch.Generator(device=device)
    rngs = {}

    def reseeder(name):
        def reset(episode_seed):
            rngs[name] = np.random.default_rng([seed, episode_seed, zlib.crc32(name.encode())])
            generator.manual_seed(seed * 1_000_003 + episode_seed)
        return reset

    def distribution(net, obs):
        return net(torch.as_tensor(np.asarray(obs, dtype=np.float32), device=device))

    @torch.no_grad()  # flow-matching modes integrate the velocity network: no graph
    def mode(net, obs):
        return distribution(net, obs).mode().cpu().numpy()

    @torch.no_grad()
    def sample(obs):
        return distribution(learner.nets.reference, obs).rsample(generator).cpu().numpy()

    def noisy(name, std):
        return lambda obs: np.clip(mode(learner.nets.reference, obs)
                                   + rngs[name].normal(0.0, std, dim), -1.0, 1.0)

    acts = {f'{NEAR_BC} mode': (lambda obs: mode(learner.nets.reference, obs), reseeder('')),
            f'{NEAR_BC} sampled': (sample, reseeder(''))}
    for std in noise_stds:
        name = f'{NEAR_BC} mode + noise {std:g}'
        acts[name] = (noisy(name, std), reseeder(name))
    if finetuned:
        acts['finetuned actor mode'] = (lambda obs: mode(learner.nets.actor, obs), reseeder(''))
    if expert is not None:
        acts['expert'] = (expert.act, lambda s: expert.reset(expert_generator(s)))
    acts['random'] = (lambda obs: rngs['random'].uniform(-1.0, 1.0, dim), reseeder('random'))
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
    """
    Return the median |a - pi_BC mode| per step and, for tanh-Gaussian kinds, pi_BC's std there.

    The std is the action's (after tanh, to first order: scale (1 - tanh(loc)^2)), so that it is
    in the units of the action error; flows have no single std.
    """
    obs, action = _steps(reference, episode)
    with torch.no_grad():
        dist = reference(obs)
        fit = {'action_error': float((action - dist.mode()).abs().median())}
        if hasattr(dist, 'scale') and hasattr(dist, 'loc'):
            fit['action_std'] = float((dist.scale * (1.0 - torch.tanh(dist.loc) ** 2)).median())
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
    """Return Spearman (and AUC on success tasks) of coherent return and score over rows."""
    values = [r['coherent_return'][reward] for r in rows]
    scores = [r['score'] for r in rows]
    # Per-step means too: where episodes end early (Hopper falls) length alone ties a sum of
    # positive rewards to the return.
    result = {'episodes': len(rows), 'spearman': spearman(values, scores),
              'spearman_per_step': spearman([r['coherent_step_mean'][reward] for r in rows],
                                            scores)}
    if success_task:
        result['auc'] = auc(values, [r['success'] for r in rows])
        for outcome, name in ((True, 'success'), (False, 'failure')):
            chosen = [v for v, r in zip(values, rows) if r['success'] == outcome]
            result[f'coherent_return_mean_{name}'] = float(np.mean(chosen)) if chosen else None
    return result


def groups(rows) -> dict:
    """Return the episode groups the agreement is reported over: all, and near BC."""
    return {'all': rows, 'near_bc': [r for r in rows if r['behaviour'].startswith(NEAR_BC)]}


def restored_run(run_dir: Path) -> ReferenceRun:
    """Return the run rebuilt from its config.yaml and checkpoint.pt, its files left alone."""
    config = load_config(str(run_dir / 'config.yaml'), {})
    if config.learner.policy.chunk != 1:
        raise ValueError(f'policy.chunk is {config.learner.policy.chunk}: the alignment scores '
                         'single-step actions (chunk 1)')
    config.demos = str(run_dir / 'demos.safetensors')  # the demonstrations the run used
    config.learner.device = 'cpu'  # one observation at a time: a run trained on a GPU too
    state = load_checkpoint(run_dir / 'checkpoint.pt')  # tensors mapped to the CPU
    # A ReferenceRun writes its demonstrations and progress.json where it runs: a scratch folder.
    with tempfile.TemporaryDirectory() as scratch:
        experiment = ReferenceRun(config, Path(scratch), progress=False)
        experiment.restore(state)
    return experiment


def expert_or_none(task: str, env):
    """Return the task's expert, or None (with a note) where the task has none."""
    try:
        return make_expert(task, env)
    except ValueError as error:
        print(f'no expert behaviour: {error}', file=sys.stderr)
        return None


def episode_row(name, seed, episode, stats, score, models, learner, outcome: str) -> dict:
    """Return one episode's task score and outcome, coherent returns, pi_BC's fit to it."""
    rewards = {m: step_rewards(model, learner.settings, episode) for m, model in models.items()}
    if not all(np.isfinite(r).all() for r in rewards.values()):
        raise ValueError(f'{name}, episode seed {seed}: a non-finite coherent reward')
    return {'behaviour': name, 'seed': seed, 'return': stats['return'],
            'success': stats['success'], 'length': stats['length'], 'outcome': outcome,
            'score': score({'eval_return_mean': stats['return'],
                            'eval_success_rate': float(stats['success'])}),
            'coherent_return': {m: float(r.sum()) for m, r in rewards.items()},
            'coherent_step_mean': {m: float(r.mean()) for m, r in rewards.items()},
            'bc_fit': bc_fit(learner.nets.reference, episode)}


def summarise(rows, models, success_task: bool) -> dict:
    """Return per behaviour: mean score and coherent returns, pi_BC's fit, the agreement."""
    summary = {}
    for name in dict.fromkeys(r['behaviour'] for r in rows):
        chosen = [r for r in rows if r['behaviour'] == name]
        summary[name] = {
            'score_mean': float(np.mean([r['score'] for r in chosen])),
            'outcomes': dict(Counter(r['outcome'] for r in chosen).most_common()),
            'coherent_return_mean': {m: float(np.mean([r['coherent_return'][m] for r in chosen]))
                                     for m in models},
            'bc_fit': {key: float(np.median([r['bc_fit'][key] for r in chosen]))
                       for key in chosen[0]['bc_fit']},
            'alignment': {m: agreement(chosen, m, success_task) for m in models}}
    return summary


def measure(run_dir: Path, episodes: int, noise_stds) -> dict:
    """Roll out every behaviour, score each episode both ways; return the report."""
    experiment = restored_run(run_dir)
    config, learner = experiment.config, experiment.learner
    if learner.nets.reference is None:
        raise ValueError(f'{run_dir} is a {config.method} run before or without pi_BC as reward '
                         '(a coherent method after BC is needed: csil, csil_mlp, csil_no_refine)')
    updates = learner.counters['updates']
    models, score = reward_models(learner), normaliser(config.task)
    acts = behaviours(learner, updates > 0, expert_or_none(config.task, experiment.env),
                      noise_stds, config.seed)
    first_seed = EVAL_SEED_OFFSET + config.seed * 1000  # the run's evaluation episodes
    rows = []
    with tqdm(total=len(acts) * episodes, unit='episode', desc='reward alignment') as bar:
        for name, (act, reset) in acts.items():
            for seed in range(first_seed, first_seed + episodes):
                reset(seed)
                episode, stats = run_episode(experiment.env, act, seed)
                rows.append(episode_row(name, seed, episode, stats, score, models, learner,
                                        episode_outcome(config.task, episode)))
                bar.update()
    success_task = experiment.success_task
    return {'task': config.task, 'method': config.method, 'seed': config.seed,
            'demos': experiment.demos.num_episodes, 'updates': updates, 'run': str(run_dir),
            'episodes_per_behaviour': episodes, 'noise_stds': list(noise_stds),
            'success_task': success_task, 'behaviours': summarise(rows, models, success_task),
            'alignment': {m: {group: agreement(chosen, m, success_task)
                              for group, chosen in groups(rows).items()} for m in models},
            'episodes': rows}


def plot(path: Path, report: dict) -> None:
    """Coherent return against task score, one panel per reward model, colour per behaviour."""
    models = list(report['alignment'])
    fig, axes = plt.subplots(1, len(models), figsize=(6.4 * len(models), 4.4), dpi=110,
                             squeeze=False)
    episodes = report['episodes']
    # Spreads the 0/1 scores of a success task; one draw per episode, the same in every panel.
    jitter = (np.random.default_rng(0).uniform(-0.08, 0.08, len(episodes))
              if report['success_task'] else np.zeros(len(episodes)))
    for ax, model in zip(axes[0], models):
        for name in report['behaviours']:
            chosen = [i for i, r in enumerate(episodes) if r['behaviour'] == name]
            ax.scatter([episodes[i]['coherent_return'][model] for i in chosen],
                       [episodes[i]['score'] + jitter[i] for i in chosen], s=14, alpha=0.6,
                       label=name)
        # Episodes off pi_BC's mode reach -1e4 while BC's own sit at +1e2 to +1e3.
        ax.set_xscale('symlog', linthresh=100.0)
        stats = report['alignment'][model]
        text = ', '.join(f'{group}: {_statistics(values)}' for group, values in stats.items())
        ylabel = ('success (jittered)' if report['success_task'] else 'normalised return')
        title = (f'{report["task"]}, {report["demos"]} demos, seed {report["seed"]}, '
                 f'{report["updates"]} updates: reward {model}\n{text}')
        label_axes(ax, f'coherent return under {model}', ylabel, title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _fmt(value) -> str:
    return 'n/a' if value is None else f'{value:.2f}'


def _statistics(values: dict) -> str:
    return f'Spearman {_fmt(values["spearman"])}' + (
        f', AUC {_fmt(values["auc"])}' if 'auc' in values else '')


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
                        help='stds of the Gaussian noise added to pi_BC mode (unit action)')
    parser.add_argument('--out', default='',
                        help='output folder (default: <run>/reward_alignment)')
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    if args.episodes < 2 or any(std <= 0.0 for std in args.noise):
        parser.error('--episodes must be >= 2 and every --noise std > 0')
    run_dir = Path(args.run)
    out_dir = Path(args.out) if args.out else run_dir / 'reward_alignment'
    try:
        report = measure(run_dir, args.episodes, args.noise)
        out_dir.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as error:
        print(f'csil-ros bench reward-alignment: {error}', file=sys.stderr)
        return 2
    (out_dir / 'reward_alignment.json').write_text(json.dumps(report, indent=1))
    plot(out_dir / 'reward_alignment.png', report)
    for name, values in report['behaviours'].items():
        returns = ', '.join(f'{m} {v:.1f}' for m, v in values['coherent_return_mean'].items())
        fit = ', '.join(f'{key} {value:.3f}' for key, value in values['bc_fit'].items())
        within = ', '.join(f'{m} {_statistics(stats)}'
                           for m, stats in values['alignment'].items())
        outcomes = ', '.join(f'{count} {kind}' for kind, count in values['outcomes'].items())
        print(f'{name}: score {values["score_mean"]:.2f} ({outcomes}), coherent return {returns}; '
              f'pi_BC per step (medians): {fit}; within: {within}')
    for model, stats in report['alignment'].items():
        print(f'reward {model}: ' + '; '.join(f'{group} {_statistics(v)}'
                                              for group, v in stats.items()))
    print(out_dir / 'reward_alignment.png')
    if args.json:
        print(json.dumps({key: value for key, value in report.items() if key != 'episodes'}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
