"""
The experiment parameter files of config/, generated from the nodes' parameter tables.

Every parameter of every node is written with its description, unit, range and default, so a
file documents itself and cannot drift from the code: `test/test_experiment_config.py` checks
that the committed files equal what this module renders. Regenerate after changing a table:

    python -m csil_ros.experiment.config_files
"""

from dataclasses import fields, MISSING
import importlib
from pathlib import Path

from csil_ros.experiment.runner import ExperimentSettings, NODE_MODULES
import yaml

CONFIG_DIR = Path(__file__).resolve().parents[2] / 'config'
SECTION_ORDER = ('experiment', 'sim_bridge', 'replay', 'learner', 'policy')

# A lockstep simulation goes stale only when it stalls: a step slowed down on a loaded host must
# not end in the policy node's safe behaviour (csil_ros/nodes/README.md, Safe behaviour).
LOCKSTEP_POLICY = {'stale_observation_timeout_s': 5.0}
# Experiment name -> (title line, {section: {parameter: value}}): only what differs from the
# node defaults. Demonstrations come from the bundled bags; the budget is sized for this
# project's 2-core reference machine (README, "Two commands").
# The main job's (README, "Two commands"): `csil-ros experiment` with no --config.
DEFAULT_EXPERIMENT = 'reach'
EXPERIMENTS = {
    'push': ('CSIL finetuning on push from 10 bundled demonstrations.', {
        'sim_bridge': {'task': 'push', 'mode': 'lockstep'},
        'replay': {'bags': ['sim_bridge/bags/push_demos_mcap'], 'contract': 'push',
                   'demo_episodes': 10},
        # 8000 collected steps kept push, the main command until reach, within 15 minutes on
        # a 2-core CPU (12.3 min measured for 10000 steps, plus 1 min of setup). BC 10k steps:
        # 10 demonstrations fit in fewer than the reference's 25k. Critic pretraining 20k SARSA
        # steps: after 5k the critic was far below its fixed point and
        # the online phase unlearned BC (README, "Push, the main job until 2026-12-24").
        'learner': {'method': 'csil', 'bc.steps': 10000, 'critic_pretrain.steps': 20000,
                    'min_online_transitions': 2000},
        'policy': {'contract': 'push', 'trigger': 'observation', 'pace_to_learner': True,
                   'eval_every_steps': 2000, 'eval_episodes': 20, 'max_env_steps': 8000,
                   **LOCKSTEP_POLICY},
    }),
    'reach_narrow': ('CSIL finetuning on reach_narrow from 10 bundled demonstrations.', {
        'sim_bridge': {'task': 'reach_narrow', 'mode': 'lockstep'},
        'replay': {'bags': ['sim_bridge/bags/reach_narrow_demos_mcap'],
                   'contract': 'reach_narrow', 'demo_episodes': 10},
        # Push's learner settings; 12k steps, 1.5 times push's budget, where the reference
        # loop's runs still moved by 0.1-0.4 between points (README, "`reach_narrow`"); 50
        # evaluation episodes, as success near 0.5 varies by +-0.14 over 50.
        'learner': {'method': 'csil', 'bc.steps': 10000, 'critic_pretrain.steps': 20000,
                    'min_online_transitions': 2000},
        'policy': {'contract': 'reach_narrow', 'trigger': 'observation',
                   'pace_to_learner': True, 'eval_every_steps': 2000, 'eval_episodes': 50,
                   'max_env_steps': 12000, **LOCKSTEP_POLICY},
    }),
}


def _variant(base: str, title: str, changes: dict) -> tuple:
    """Return the EXPERIMENTS entry of `base` with `changes` ({section: {parameter: value}})."""
    sections = EXPERIMENTS[base][1]
    if set(changes) - set(sections):
        raise ValueError(f'{base} has no sections {sorted(set(changes) - set(sections))}')
    return (title, {name: {**values, **changes.get(name, {})}
                    for name, values in sections.items()})


EXPERIMENTS['reach_narrow_d5'] = _variant(
    'reach_narrow', 'CSIL finetuning on reach_narrow from 5 bundled demonstrations, the reward '
    'in the actor objective, no reward refinement.', {
        'replay': {'demo_episodes': 5},
        # The one configuration measured here to lift every weak BC seed of an arm task
        # (README, "The reward in the actor's objective"): the actor climbs the reward model's
        # log ratio exactly (reward_in_q), beta 0.2 anchors it to pi_BC (below 1/3, the bound
        # for a 3-d action), and the reward stays pi_BC's, as refinement took the lift back.
        'learner': {'finetune.reward_in_q': True, 'finetune.beta': 0.2,
                    'finetune.refine_reward': False},
    })


def _reach_task_variant(task: str, title: str) -> tuple:
    """Return reach_narrow_d5's experiment on another reach task, from its bag's first 10."""
    return _variant('reach_narrow_d5', title, {
        'sim_bridge': {'task': task},
        'replay': {'bags': [f'sim_bridge/bags/{task}_demos_mcap'], 'contract': task,
                   'demo_episodes': 10},
        'policy': {'contract': task},
    })


# reach_narrow_d5's learner on a patch 2.2 times as large. The bag's first 10 demonstrations
# are a strong set (BC 0.94-0.96; other sets of 10: 0.46-1.00, sim_bridge/tasks/README.md), so
# this run shows whether finetuning keeps a good BC; config/reference_reach_mid.yaml, a new
# demonstration set per seed, lifts weak ones a little (README, "`reach_mid`").
EXPERIMENTS['reach_mid'] = _reach_task_variant(
    'reach_mid', 'CSIL finetuning on reach_mid from 10 bundled demonstrations, the reward in '
    'the actor objective, no reward refinement.')
# The same learner on the whole half-annulus of targets with a 4 cm tolerance, where the bag's
# 10 demonstrations leave BC at 0.28-0.52 (median 0.36): the default experiment, the one arm
# task whose BC it lifts from a bag through the node suite (README, "`reach`"); 12k steps take
# 23-33 min here.
EXPERIMENTS['reach'] = _reach_task_variant(
    'reach', 'Default experiment: CSIL finetuning on reach from 10 bundled demonstrations, the '
    'reward in the actor objective, no reward refinement.')


def _locomotion(task: str, title: str) -> tuple:
    """
    Return the EXPERIMENTS entry of a Gymnasium locomotion task (contract config/contracts).

    Every task's bag is bundled in sim_bridge/bags; where one is missing (a copy without it),
    the replay node exits at start saying how to record it.
    """
    return (f'CSIL finetuning on {title} from 10 demonstrations of a SAC expert.', {
        # 100k steps at CSIL's measured 9.4 updates/s on one thread (README, "Compute") take
        # about 3 h through the reference loop, ~3.3 h through the node suite, plus 25k BC
        # steps (~9 min): the 4 h timeout has room for both, and for BC before the first weights.
        'experiment': {'timeout_s': 14400.0, 'startup_timeout_s': 1800.0},
        'sim_bridge': {'task': task, 'mode': 'lockstep'},
        'replay': {'bags': [f'sim_bridge/bags/{task}_demos_mcap'], 'contract': task,
                   'demo_episodes': 10},
        # The paper's settings (shared/reference/csil-implementation.md), written out so that
        # a change of the node defaults does not change these experiments.
        'learner': {'method': 'csil', 'bc.steps': 25000, 'critic_pretrain.steps': 5000,
                    'min_online_transitions': 10000},
        # The paper runs 250k environment steps; 100k fit this project's 2-core machine.
        'policy': {'contract': task, 'trigger': 'observation', 'pace_to_learner': True,
                   'eval_every_steps': 10000, 'eval_episodes': 10, 'max_env_steps': 100000,
                   **LOCKSTEP_POLICY},
    })


EXPERIMENTS.update({
    'hopper': _locomotion('hopper', 'Hopper-v5'),
    'halfcheetah': _locomotion('halfcheetah', 'HalfCheetah-v5'),
    'walker2d': _locomotion('walker2d', 'Walker2d-v5'),
    'ant': _locomotion('ant', 'Ant-v5 (no contact forces in the observation)'),
})


def parameter_tables() -> dict:
    """Return {section: {name: (default, description, limits, read_only)}} for every section."""
    tables = {'experiment': {
        f.name: (f.default if f.default is not MISSING else f.default_factory(),
                 f.metadata['doc'], None, True) for f in fields(ExperimentSettings)}}
    for section, module in NODE_MODULES.items():
        tables[section] = importlib.import_module(module).PARAMETERS
    return tables


def _scalar(value) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=1000).strip().removesuffix(
        '\n...').removesuffix('...').strip()


def _describe(default, description, limits, read_only) -> str:
    parts = [description.rstrip('.') + '.']
    if limits is not None:
        parts.append(f'Range {limits[0]} .. {limits[1]}.')
    parts.append(f'Default: {_scalar(default)}.')
    if read_only:
        parts.append('Read-only.')
    return ' '.join(parts)


def _wrap(text: str, indent: str, width: int = 99) -> list:
    lines, line = [], f'{indent}#'
    for word in text.split():
        if len(line) + 1 + len(word) > width and line != f'{indent}#':
            lines.append(line)
            line = f'{indent}#'
        line += f' {word}'
    return lines + [line]


def render_section(table: dict, values: dict) -> list:
    """Return the YAML lines of one node's ros__parameters, nested by dotted names."""
    unknown = sorted(set(values) - set(table))
    if unknown:
        raise ValueError(f'unknown parameters {unknown}')
    lines, opened = [], ()
    for name, (default, description, limits, read_only) in table.items():
        *groups, leaf = name.split('.')
        common = 0
        while common < min(len(groups), len(opened)) and groups[common] == opened[common]:
            common += 1
        for depth in range(common, len(groups)):
            lines.append(f'{"  " * (2 + depth)}{groups[depth]}:')
        opened = tuple(groups)
        indent = '  ' * (2 + len(groups))
        lines += _wrap(_describe(default, description, limits, read_only), indent)
        lines.append(f'{indent}{leaf}: {_scalar(values.get(name, default))}')
    return lines


def flat_parameters(values: dict, prefix: str = '') -> dict:
    """Return {dotted name: value} of a nested ros__parameters dict."""
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(flat_parameters(value, f'{prefix}{key}.'))
        else:
            flat[f'{prefix}{key}'] = value
    return flat


def flat_names(values: dict) -> list:
    """Return the dotted parameter names of a nested ros__parameters dict."""
    return list(flat_parameters(values))


def check_parameters(sections: dict) -> None:
    """Raise ValueError naming any parameter that its node does not declare."""
    tables = parameter_tables()
    for section, values in sections.items():
        unknown = sorted(set(flat_names(values)) - set(tables[section]))
        if unknown:
            raise ValueError(f'unknown parameters in {section}: {unknown} (the node declares '
                             f'{sorted(tables[section])})')


def render(name: str) -> str:
    """Return the text of config/experiment_<name>.yaml."""
    title, overrides = EXPERIMENTS[name]
    tables = parameter_tables()
    lines = [f'# {title}', '#',
             f'#   csil-ros experiment --config config/experiment_{name}.yaml',
             '#', "# A ROS 2 parameters file: one section per node, plus the runner's own",
             '# (experiment). Generated by `python -m csil_ros.experiment.config_files` from the',
             "# nodes' parameter tables; edit the values freely, regenerate after adding one."]
    for section in SECTION_ORDER:
        lines += ['', f'{section}:', '  ros__parameters:']
        lines += render_section(tables[section], overrides.get(section, {}))
    return '\n'.join(lines) + '\n'


def write_changed(source: Path, changes: dict, path: Path) -> Path:
    """
    Write the parameter file `source` with `changes` merged in to `path`; return `path`.

    `changes` maps a node section to {parameter: value}; a dict value updates a parameter group
    (such as learner's `bc`) key by key instead of replacing it.
    """
    raw = yaml.safe_load(Path(source).read_text())
    for section, values in changes.items():
        params = raw[section]['ros__parameters']
        for key, value in values.items():
            if isinstance(value, dict):
                params.setdefault(key, {}).update(value)
            else:
                params[key] = value
    Path(path).write_text(yaml.safe_dump(raw, sort_keys=False))
    return Path(path)


def main() -> int:
    """Write every experiment file into config/."""
    for name in EXPERIMENTS:
        path = CONFIG_DIR / f'experiment_{name}.yaml'
        path.write_text(render(name))
        print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
