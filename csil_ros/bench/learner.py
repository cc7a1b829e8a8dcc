"""
`csil-ros bench learner`: update steps per second of CSIL and SAC against the matmul roofline.

CSIL at the default sizes (HetStat policy, or the class --policy names; 256 demo + 256 online
transitions, push's observation and action sizes) and a plain SAC update with the
same widths (MLP policy, 512 online transitions) for scale. The roofline is this machine's
measured float32 GEMM rate; roofline_fraction = FLOPs per CSIL update x updates per second /
that rate.
"""

import argparse
import json
import time

from csil_ros.bench.flops import count_flops, matmul_gflops
from csil_ros.core.config import LearnerConfig, POLICY_KINDS, PolicyConfig, ReplayConfig
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.learning import Learner
import numpy as np
import torch

DEFAULT_OBS_DIM, DEFAULT_ACTION_DIM = 16, 3  # the 'push' task (sim_bridge/tasks/push.py)


def _learner(method, obs_dim, action_dim, policy_kind, threads, seed=0, ode_steps=8):
    rng = np.random.default_rng(seed)
    demos = transitions_from_episodes([
        {'observations': rng.normal(size=(101, obs_dim)),
         'actions': np.tanh(rng.normal(size=(100, action_dim))), 'terminal': False}
        for _ in range(10)])
    replay = ReplayConfig(min_online_transitions=1)
    if method == 'sac':
        replay = ReplayConfig(online_batch_size=512, demo_batch_size=0, min_online_transitions=1)
    policy = PolicyConfig(kind=policy_kind, flow_matching_steps=ode_steps)
    config = LearnerConfig(method=method, policy=policy, replay=replay, seed=seed,
                           torch_threads=threads)
    learner = Learner(obs_dim, action_dim, config, demos if method != 'sac' else None)
    learner.start_finetuning()
    count = 20_000
    learner.online_replay.add(
        rng.normal(size=(count, obs_dim)), np.tanh(rng.normal(size=(count, action_dim))),
        rng.normal(size=count), rng.normal(size=(count, obs_dim)), rng.random(count) < 0.01)
    return learner


def _rate(learner, seconds):
    for _ in range(3):
        learner.update()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        learner.update()
        count += 1
    return count / (time.perf_counter() - start)


def run(seconds: float, obs_dim: int, action_dim: int, policy: str, threads: int,
        ode_steps: int = PolicyConfig.flow_matching_steps) -> dict:
    """Measure and return the report."""
    if threads:
        torch.set_num_threads(threads)
    method = 'csil_mlp' if policy == 'mlp' else 'csil'
    csil = _learner(method, obs_dim, action_dim, policy, threads, ode_steps=ode_steps)
    sac = _learner('sac', obs_dim, action_dim, 'mlp', threads)
    csil_flops = count_flops(csil.update)
    sac_flops = count_flops(sac.update)
    roofline = matmul_gflops(seconds=min(2.0, seconds))
    csil_rate = _rate(csil, seconds)
    sac_rate = _rate(sac, seconds)
    return {
        'csil_updates_per_s': round(csil_rate, 2),
        'sac_updates_per_s': round(sac_rate, 2),
        'csil_gflop_per_update': round(csil_flops / 1e9, 4),
        'sac_gflop_per_update': round(sac_flops / 1e9, 4),
        'csil_achieved_gflops': round(csil_flops * csil_rate / 1e9, 2),
        'matmul_gflops': round(roofline, 2),
        'roofline_fraction': round(csil_flops * csil_rate / 1e9 / roofline, 3),
        'policy': policy, 'flow_matching_steps': ode_steps, 'obs_dim': obs_dim,
        'action_dim': action_dim,
        'batch': '256 demo + 256 online', 'threads': torch.get_num_threads(),
        'seconds_per_case': seconds, 'torch': torch.__version__,
    }


def main(argv=None) -> int:
    """Entry point of `csil-ros bench learner`."""
    parser = argparse.ArgumentParser(prog='csil-ros bench learner', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--seconds', type=float, default=10.0, help='timing per case')
    parser.add_argument('--obs-dim', type=int, default=DEFAULT_OBS_DIM)
    parser.add_argument('--action-dim', type=int, default=DEFAULT_ACTION_DIM)
    parser.add_argument('--policy', choices=POLICY_KINDS, default='hetstat',
                        help='policy class of the CSIL learner (SAC keeps the MLP)')
    parser.add_argument('--flow-matching-steps', type=int,
                        default=PolicyConfig.flow_matching_steps,
                        help='Euler steps of the flow-matching policies (cost is linear in it)')
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    parser.add_argument('--json', action='store_true', help='JSON object as the last line')
    args = parser.parse_args(argv)
    report = run(args.seconds, args.obs_dim, args.action_dim, args.policy, args.threads,
                 args.flow_matching_steps)
    print(f'CSIL ({args.policy}) update: {report["csil_updates_per_s"]:.1f}/s, '
          f'{report["csil_gflop_per_update"]:.3f} GFLOP each -> '
          f'{report["csil_achieved_gflops"]:.1f} GFLOP/s')
    print(f'SAC update (MLP, same widths): {report["sac_updates_per_s"]:.1f}/s')
    print(f'float32 GEMM roofline: {report["matmul_gflops"]:.1f} GFLOP/s on '
          f'{report["threads"]} threads; CSIL reaches {report["roofline_fraction"]:.1%}')
    if args.json:
        print(json.dumps(report))
    return 0
