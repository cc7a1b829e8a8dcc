"""
`csil-ros bench figure2`: the seed's Figure 2, regenerated for our policy classes.

Each policy class is fitted by BC to the same 1-D toy data: states uniform in [-1, 1], actions on
two branches 0.5 sin(3 s) +- 0.3 (a bimodal demonstrator). Samples of the initial and the
trained policy are drawn over a state range that extends well outside the data. The stationary
classes (HetStat, stationary spline flow, stationary flow matching) fit the data and return to
their prior away from it; the heteroscedastic MLP and the MLP-fed flows extrapolate, most of
them towards the action limits.
The report gives, near (|s| in [2, 6]) and far (|s| in [10, 50]) from the data, the sample mean
and spread and the KL divergence to the uniform prior of the coherent reward, the numbers
test_figure2.py asserts (far band). How far the data's influence reaches differs by class: the
stationary flow-matching velocity extrapolates a few data widths before it vanishes.
"""

import argparse
import json
from pathlib import Path
import time

from csil_ros.core.config import BCConfig, CriticConfig, LearnerConfig, PolicyConfig
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.learning import Learner
from csil_ros.core.spaces import uniform_prior_log_prob
import numpy as np
import torch

# kind -> panel title; the figure has the heteroscedastic classes in its top row and their
# stationary counterparts below
CLASSES = {
    'mlp': 'heteroscedastic MLP',
    'flow_mlp': 'spline flow (MLP features)',
    'flow_matching_mlp': 'flow matching (MLP velocity)',
    'hetstat': 'HetStat (stationary)',
    'flow': 'spline flow (stationary)',
    'flow_matching': 'flow matching (stationary)',
}
STATIONARY = ('hetstat', 'flow', 'flow_matching')
DATA_RANGE = (-1.0, 1.0)
# |state| bands of the report: a few data widths away, and far away
BANDS = {'near': (2.0, 6.0), 'far': (10.0, 50.0)}


def toy_demonstrations(count: int = 400, seed: int = 0):
    """Return the 1-D bimodal toy demonstrations as a DemonstrationSet."""
    rng = np.random.default_rng(seed)
    states = np.sort(rng.uniform(*DATA_RANGE, count + 1))
    branch = rng.choice((-0.3, 0.3), count)
    actions = 0.5 * np.sin(3.0 * states[:-1]) + branch + 0.03 * rng.normal(size=count)
    return transitions_from_episodes([{'observations': states[:, None],
                                       'actions': np.clip(actions, -0.99, 0.99)[:, None],
                                       'terminal': False}])


def policy_config(kind: str, width: int, features: int) -> PolicyConfig:
    """Return the architecture of one panel (the same widths for every class)."""
    return PolicyConfig(kind=kind, hidden_sizes=(width, width), num_features=features)


def train(kind: str, demos, steps: int, width: int = 256, features: int = 256,
          batch_size: int = 256, seed: int = 0):
    """Return (initial policy, trained policy) of one class after BC on demos."""
    # The seed's figure fits the flows by likelihood alone (flow_mode_weight 0), and so does
    # this one: the mode term would pull a bimodal fit's deterministic action onto the mean.
    bc = BCConfig(steps=steps, batch_size=batch_size, flow_mode_weight=0.0)
    config = LearnerConfig(method='bc', policy=policy_config(kind, width, features),
                           critic=CriticConfig(hidden_size=8), bc=bc, seed=seed,
                           torch_threads=1)
    learner = Learner(1, 1, config, demos)
    initial = Learner(1, 1, config, demos).policy  # same seed: the same initial weights
    learner.pretrain_policy(progress=False)
    return initial.eval(), learner.policy.eval()


@torch.no_grad()
def samples(policy, states: np.ndarray, per_state: int, seed: int = 0) -> np.ndarray:
    """Return (len(states), per_state) action samples."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.as_tensor(np.repeat(states, per_state)[:, None], dtype=torch.float32)
    return policy(obs).rsample(gen).view(len(states), per_state).numpy()


@torch.no_grad()
def far_statistics(policy, states, per_state: int = 2000, seed: int = 0) -> dict:
    """
    Return the sample mean, std and KL to the uniform prior, averaged over states.

    KL(q || p) = E_q[log q(a|s)] + log 2 is the mean coherent reward over alpha (seed Definition
    1: near 0 out of distribution), a Monte-Carlo estimate from per_state samples per state.
    """
    gen = torch.Generator().manual_seed(seed)
    obs = torch.as_tensor(np.repeat(states, per_state)[:, None], dtype=torch.float32)
    dist = policy(obs)
    action = dist.rsample(gen)
    kl = (dist.log_prob(action) - uniform_prior_log_prob(1)).view(len(states), per_state)
    action = action.view(len(states), per_state)
    return {'abs_mean': float(action.mean(1).abs().mean()), 'std': float(action.std(1).mean()),
            'kl_to_prior': float(kl.mean(1).mean())}


def symlog_states(state_range: float, count: int) -> np.ndarray:
    """Return states evenly spaced on a symlog axis: linear in [-1, 1], log10 beyond."""
    extent = 1.0 + np.log10(state_range)
    u = np.linspace(-extent, extent, count)
    return np.where(np.abs(u) <= 1.0, u, np.sign(u) * 10.0 ** (np.abs(u) - 1.0))


def figure(results: dict, demos, states: np.ndarray, path: str, per_state: int) -> None:
    """Draw one panel per class: data, initial and trained samples; save a PNG."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot

    columns = min(3, len(results))
    rows = -(-len(results) // columns)
    fig, axes = pyplot.subplots(rows, columns, figsize=(3.3 * columns, 2.6 * rows), sharex=True,
                                sharey=True, squeeze=False, constrained_layout=True)
    x = np.repeat(states, per_state)
    for ax, (kind, (initial, trained)) in zip(axes.ravel(), results.items()):
        ax.axvspan(*DATA_RANGE, color='0.93', zorder=0)
        ax.scatter(demos.observation[:, 0], demos.action[:, 0], s=0.8, color='0.35',
                   linewidths=0, label='data')
        ax.scatter(x, samples(initial, states, per_state).ravel(), s=1.2, color='tab:blue',
                   alpha=0.3, linewidths=0, rasterized=True, label='initial')
        ax.scatter(x, samples(trained, states, per_state, seed=1).ravel(), s=1.2,
                   color='tab:orange', alpha=0.5, linewidths=0, rasterized=True,
                   label='trained')
        ax.set_title(CLASSES[kind], fontsize=9)
        ax.set_xscale('symlog', linthresh=1.0)
        ax.set_ylim(-1.05, 1.05)
    fig.supxlabel('state (symlog axis: linear on the data, logarithmic beyond)', fontsize=9)
    for ax in axes[:, 0]:
        ax.set_ylabel('action')
    axes[0, 0].legend(loc='lower left', fontsize=7, markerscale=5, frameon=False)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    pyplot.close(fig)


def band_states(low: float, high: float) -> np.ndarray:
    """Return 12 states with |s| in [low, high], both signs."""
    side = np.geomspace(low, high, 6)
    return np.concatenate((-side, side))


def run(steps: int, state_range: float, output: str, width: int, features: int,
        kinds=tuple(CLASSES)) -> dict:
    """Train every class, write the figure when output is given, return the report."""
    torch.set_num_threads(1)
    demos = toy_demonstrations()
    bands = {name: band_states(*limits) for name, limits in BANDS.items()}
    results, report = {}, {}
    for kind in kinds:
        start = time.perf_counter()
        results[kind] = train(kind, demos, steps, width, features)
        seconds = time.perf_counter() - start
        report[kind] = {
            stage: {name: far_statistics(policy, states) for name, states in bands.items()}
            for stage, policy in zip(('initial', 'trained'), results[kind])}
        report[kind].update(bc_seconds=round(seconds, 1), stationary=kind in STATIONARY)
    if output:
        figure(results, demos, symlog_states(state_range, 141), output, 12)
    return report


def main(argv=None) -> int:
    """Entry point of `csil-ros bench figure2`."""
    parser = argparse.ArgumentParser(prog='csil-ros bench figure2', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--steps', type=int, default=3000, help='BC steps per class')
    parser.add_argument('--range', type=float, default=50.0, dest='state_range',
                        help='plot states in [-range, range] (the data lie in [-1, 1])')
    parser.add_argument('--width', type=int, default=256, help='torso widths')
    parser.add_argument('--features', type=int, default=256, help='stationary features')
    parser.add_argument('--output', default='csil_ros/docs/figure2.png',
                        help="PNG path ('' = none)")
    parser.add_argument('--json', action='store_true', help='JSON object as the last line')
    args = parser.parse_args(argv)
    report = run(args.steps, args.state_range, args.output, args.width, args.features)
    print('KL to the uniform prior (nats) and |mean action|, initial -> trained, '
          + ', '.join(f'{name} |s| in {limits}' for name, limits in BANDS.items()))
    for kind, row in report.items():
        cells = [f'{name}: KL {row["initial"][name]["kl_to_prior"]:.2f} -> '
                 f'{row["trained"][name]["kl_to_prior"]:.2f}, |mean| '
                 f'{row["initial"][name]["abs_mean"]:.2f} -> '
                 f'{row["trained"][name]["abs_mean"]:.2f}' for name in BANDS]
        print(f'{CLASSES[kind]:29s} ' + '; '.join(cells) + f' (BC {row["bc_seconds"]} s)')
    if args.output:
        print(f'figure: {args.output}')
    if args.json:
        print(json.dumps(report))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
