"""
`csil-ros bench pipeline`: env steps per second of the ROS experiment vs the reference loop.

Both run the same CSIL learner settings on the push task with one update per collected step
(BC and critic pretraining cut short, since they are not what is measured): the single-process
reference loop (`csil_ros/reference`), and the experiment runner with every node as its own
process over DDS in lockstep (`csil_ros/experiment`). The rate is taken over the online phase
only, from the evaluation at `min_online_transitions` (updates start) to the last one, so both
include the same evaluation episodes and neither includes pretraining. The ratio shows what the
transport and the process split cost: the target is >= 0.5.
"""

import argparse
import json
from pathlib import Path
import tempfile

from csil_ros.core.config import learner_config_from_dict
from csil_ros.experiment.config_files import CONFIG_DIR
from csil_ros.experiment.runner import Experiment, ExperimentSettings, load_parameter_file
from csil_ros.reference.loop import ReferenceConfig, run as run_reference


def _online_rate(rows, start_step):
    """Return collected steps per second between the evaluation at start_step and the last."""
    first = next(r for r in rows if r['env_steps'] >= start_step)
    last = rows[-1]
    return (last['env_steps'] - first['env_steps']) / max(last['wall_s'] - first['wall_s'], 1e-9)


def reference_rate(args, folder: Path) -> dict:
    """Run the reference loop; return its online steps/s and updates."""
    learner = learner_config_from_dict({
        'method': 'csil', 'torch_threads': 1, 'bc': {'steps': args.pretrain_steps},
        'critic_pretrain': {'steps': args.pretrain_steps},
        'replay': {'min_online_transitions': args.min_online}})
    config = ReferenceConfig(task='push', env_steps=args.env_steps, eval_every=args.min_online,
                             eval_episodes=1, checkpoint_every=10**9, learner=learner)
    summary = run_reference(config, folder, resume=False, progress=False)
    rows = json.loads((folder / 'metrics.json').read_text())['evaluations']
    return {'steps_per_s': _online_rate(rows, args.min_online), 'updates': summary['updates']}


def experiment_rate(args, folder: Path) -> dict:
    """Run the node suite on the push experiment's file with the same settings."""
    sections = load_parameter_file(CONFIG_DIR / 'experiment_push.yaml')
    sections['learner'].update({
        'torch_threads': 1, 'min_online_transitions': args.min_online,
        'bc': {'steps': args.pretrain_steps}, 'critic_pretrain': {'steps': args.pretrain_steps}})
    sections['policy'].update({'max_env_steps': args.env_steps,
                               'eval_every_steps': args.min_online, 'eval_episodes': 1})
    summary = Experiment(sections, ExperimentSettings(), folder, progress=False).run()
    rows = json.loads((folder / 'metrics.json').read_text())['evaluations']
    return {'steps_per_s': _online_rate(rows, args.min_online),
            'updates': summary['learner_status'].get('updates')}


def main(argv=None) -> int:
    """Run both; print a report and, with --json, one JSON line last."""
    parser = argparse.ArgumentParser(prog='csil-ros bench pipeline', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--env-steps', type=int, default=5000)
    parser.add_argument('--min-online', type=int, default=1000,
                        help='BC-collected steps before updates start (also the eval period)')
    parser.add_argument('--pretrain-steps', type=int, default=300)
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix='csil-pipeline-') as tmp:
        reference = reference_rate(args, Path(tmp) / 'reference')
        print(f'reference loop: {reference["steps_per_s"]:.1f} env steps/s online '
              f'({reference["updates"]} updates)', flush=True)
        experiment = experiment_rate(args, Path(tmp) / 'experiment')
        print(f'node suite (lockstep, separate processes): {experiment["steps_per_s"]:.1f} env '
              f'steps/s online ({experiment["updates"]} updates)', flush=True)
    ratio = experiment['steps_per_s'] / reference['steps_per_s']
    print(f'ratio {ratio:.2f} (target >= 0.5)')
    if args.json:
        print(json.dumps({'benchmark': 'pipeline', 'env_steps': args.env_steps,
                          'reference_steps_per_s': reference['steps_per_s'],
                          'experiment_steps_per_s': experiment['steps_per_s'], 'ratio': ratio,
                          'reference_updates': reference['updates'],
                          'experiment_updates': experiment['updates'], 'target_ratio': 0.5}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
