"""
Run one experiment of the ROS node suite from one parameter file.

    csil-ros experiment                       # the default: config/experiment_reach.yaml
    csil-ros experiment --config push         # config/experiment_push.yaml
    ros2 run csil_ros experiment --config config/experiment_hopper.yaml --robots 2

Every node runs as its own process on an isolated ROS domain (discovery limited to this host
unless the file says otherwise); the run folder receives the parameter file used, metrics
(CSV and JSON), the learning curve, the final policy, TensorBoard events (learner/tensorboard)
and one log per node (logs/).
"""

import argparse
from dataclasses import fields
from pathlib import Path
import shutil
import sys

from csil_ros.experiment.config_files import check_parameters, DEFAULT_EXPERIMENT
from csil_ros.experiment.runner import (default_run_dir, Experiment, ExperimentError,
                                        ExperimentInterrupted, ExperimentSettings,
                                        load_parameter_file)
from csil_ros.nodes.paths import config_file


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='csil-ros experiment', description=__doc__.strip().splitlines()[0],
        epilog=__doc__.split('\n\n', 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--config', default=DEFAULT_EXPERIMENT,
                        help="parameter file, a file name in config/, or an experiment's name "
                        f'(push: config/experiment_push.yaml; default: {DEFAULT_EXPERIMENT})')
    parser.add_argument('--run-dir', help='run folder (default: runs/experiment/'
                        '<name>-<method>-s<seed>, config/experiment_<name>.yaml)')
    parser.add_argument('--robots', type=int, help='bridge + policy pairs')
    parser.add_argument('--env-steps', type=int,
                        help='collected environment steps per robot (policy.max_env_steps)')
    parser.add_argument('--method', help='learner.method (csil, csil_mlp, csil_no_refine, '
                        'sqil, bc, sac)')
    parser.add_argument('--seed', type=int, help='seed of the learner and the bridge')
    parser.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID (default: from the pid)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    return parser


def _apply_overrides(sections: dict, args) -> dict:
    overrides = {('experiment', 'robots'): args.robots,
                 ('experiment', 'domain_id'): args.domain_id,
                 ('policy', 'max_env_steps'): args.env_steps,
                 ('learner', 'method'): args.method,
                 ('learner', 'seed'): args.seed, ('sim_bridge', 'seed'): args.seed}
    for (section, key), value in overrides.items():
        if value is not None:
            sections[section][key] = value
    return sections


def settings_from(section: dict) -> ExperimentSettings:
    """Build the runner's settings from its section, naming unknown keys."""
    known = {f.name for f in fields(ExperimentSettings)}
    unknown = sorted(set(section) - known)
    if unknown:
        raise ValueError(f'unknown keys in experiment: {unknown}; known: {sorted(known)}')
    return ExperimentSettings(**section)


def _clear_run_dir(run_dir: Path):
    """Remove an earlier run in `run_dir` (runs are not resumed); refuse any other folder."""
    if not run_dir.exists():
        return
    if not (run_dir / 'config.yaml').is_file() or not (run_dir / 'logs').is_dir():
        raise ValueError(f'{run_dir} exists and is not an experiment run folder: not touching it')
    shutil.rmtree(run_dir)


def experiment_file(name_or_path: str) -> Path:
    """
    Resolve --config: a path, a file name in config/, or an experiment's name.

    An experiment's name is its file's without the prefix: 'push' is
    config/experiment_push.yaml, 'reach_narrow_d5' config/experiment_reach_narrow_d5.yaml.
    """
    try:
        return config_file(name_or_path)
    except FileNotFoundError as plain:
        if Path(name_or_path).suffix or len(Path(name_or_path).parts) > 1:
            raise
        try:
            return config_file(f'experiment_{name_or_path}')
        except FileNotFoundError:
            raise plain from None


def main(argv=None) -> int:
    """Run the experiment, print BC's and the finetuned policy's evaluation; 0 on success."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        path = experiment_file(args.config)
        sections = _apply_overrides(load_parameter_file(path), args)
        check_parameters(sections)
        settings = settings_from(sections['experiment'])
        run_dir = Path(args.run_dir or settings.run_dir or default_run_dir(sections, Path(path)))
        _clear_run_dir(run_dir)
        experiment = Experiment(sections, settings, run_dir, progress=not args.no_progress)
    except (OSError, ValueError, TypeError) as err:
        print(f'csil-ros experiment: error: {err}', file=sys.stderr)
        return 2
    print(f'experiment {path} -> {run_dir} (ROS_DOMAIN_ID {experiment.domain_id})', flush=True)
    try:
        summary = experiment.run()
    except ExperimentInterrupted as err:
        print(f'csil-ros experiment: {err}\nrun folder (partial): {run_dir}', file=sys.stderr)
        return 130  # the shell's code for a run ended by SIGINT
    except ExperimentError as err:
        print(f'csil-ros experiment: {err}\nrun folder (partial): {run_dir}', file=sys.stderr)
        return 1
    key = 'eval_success_rate' if summary['success_task'] else 'eval_return_mean'
    what = 'success' if summary['success_task'] else 'return'
    bc, final = summary['bc'], summary['final']
    if bc is None:  # a wall budget can end a run before its first evaluation block
        print(f'no evaluation block finished within the wall budget\n'
              f'wall {summary["wall_s"]:.0f} s; run folder: {run_dir}')
        return 0
    print(f'BC policy: evaluation {what} {bc[key]:.2f} ({bc["episodes"]} episodes)\n'
          f'{summary["method"]} after {final["env_steps"]} environment steps and '
          f'{final["updates"]} updates: evaluation {what} {final[key]:.2f}\n'
          f'wall {summary["wall_s"]:.0f} s; run folder: {run_dir}')
    if summary['ended_by'] == 'wall_budget':
        print(f'ended by the wall budget: {sum(summary["published_transitions"].values())} '
              f'transitions published, lost {summary["lost_transitions"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
