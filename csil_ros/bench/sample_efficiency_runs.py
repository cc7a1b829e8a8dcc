"""
One run of the sample-efficiency grid: its parameters, through either transport, and its rows.

The harness (`sample_efficiency`) decides which (task, method, demos, seed) runs and summarises
them; this module makes one: the task's experiment file with the --set overrides applied
(`experiment_sections`), run through the node suite (`run_ros`) or the single-process reference
loop (`run_reference`), read back as evaluation rows (`load_rows`) and scored (`normaliser`).
A results folder records the overrides its runs were made with (`record_settings`).
"""

import argparse
import json
from pathlib import Path

from csil_ros.contract.schema import load_contract
from csil_ros.core.config import learner_config_from_dict
from csil_ros.experiment.cli import settings_from
from csil_ros.experiment.config_files import CONFIG_DIR
from csil_ros.experiment.runner import Experiment, ExperimentError, load_parameter_file
from csil_ros.importer.cli import import_demonstrations
from csil_ros.nodes.learner_parameters import run_paths
from csil_ros.nodes.paths import config_file, data_path
from csil_ros.reference.loop import ReferenceConfig, run
from sim_bridge.tasks import EXPERT_DIR, SUCCESS_TASKS
import yaml

SETTINGS = 'settings.json'  # a results folder's overrides (record_settings)
# The learner parameters of the experiment file that the reference loop reads. It does one
# update per collected step on one torch thread, so the node's rate, publishing, checkpoint and
# status parameters mean nothing there; method and seed are the grid's.
REFERENCE_LEARNER_KEYS = ('bc', 'critic_pretrain', 'finetune', 'policy', 'critic', 'replay',
                          'min_online_transitions', 'variance_precision')


class SettingsMismatch(ValueError):
    """A run asked into a results folder made with other overrides."""


class OverrideNotApplied(ValueError):
    """A --set the chosen transport would not apply (refused instead of ignored)."""


def check_reference_overrides(overrides) -> None:
    """Raise OverrideNotApplied for --set learner.X that the reference loop does not read."""
    ignored = sorted({f'learner.{name}' for section, name, _ in overrides if section == 'learner'
                      and name.split('.')[0] not in REFERENCE_LEARNER_KEYS})
    if ignored:
        raise OverrideNotApplied(
            f'--set {", ".join(ignored)}: the reference loop does not read it (it reads learner.'
            f'{{{",".join(REFERENCE_LEARNER_KEYS)}}}; the grid sets method and seed); use '
            '--transport ros for the node parameters')


def learning_overrides(overrides) -> list:
    """Return the overrides that change what a run learns, sorted, as 'section.name=value'."""
    return sorted({f'{section}.{name}=' + (value if isinstance(value, str) else json.dumps(value))
                   for section, name, value in overrides
                   if section != 'experiment' and (section, name) != ('learner', 'policy.kind')})


def record_settings(results: Path, overrides: list, no_run: bool) -> list:
    """
    Return the overrides of the folder's runs: recorded at its first run, checked at later ones.

    With --no-run (nothing runs) the recorded ones are returned whatever was asked; a folder
    from before settings.json existed counts as made with the overrides asked.
    """
    path = results / SETTINGS
    if path.is_file():
        recorded = json.loads(path.read_text())['overrides']
        if recorded != overrides and not no_run:
            raise SettingsMismatch(
                f'{results} holds runs made with --set {recorded or "(none)"}, this command '
                f'asks for {overrides or "(none)"}: give another --results folder')
        return recorded
    if not no_run:
        results.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({'overrides': overrides}, indent=1) + '\n')
    return overrides


def normaliser(task: str):
    """Return a function from a raw evaluation row to the task's score."""
    if task in SUCCESS_TASKS:
        return lambda row: row['eval_success_rate']
    record = EXPERT_DIR / f'{task}.json'
    if not record.is_file():
        raise FileNotFoundError(f'no expert record {record}: normalised returns need the expert '
                                f'and random returns (csil-ros train-expert --task {task})')
    returns = json.loads(record.read_text())
    expert, random = returns['expert_return_mean'], returns['random_return_mean']
    return lambda row: (row['eval_return_mean'] - random) / (expert - random)


def parse_override(text: str):
    """Parse 'section.name=value' (name may be dotted, value YAML) into (section, name, value)."""
    key, sep, value = text.partition('=')
    section, dot, name = key.partition('.')
    if not sep or not dot or not name:
        raise argparse.ArgumentTypeError(f'expected section.name=value, got {text!r}')
    return section, name, yaml.safe_load(value)


def experiment_sections(task: str, overrides: list) -> dict:
    """
    Read the task's experiment file and apply (section, dotted name, value) overrides.

    A whole number given for a parameter the file holds as a float becomes a float: YAML reads
    `reward_learning_rate=1000` as an int, which a node's DOUBLE parameter refuses.
    """
    sections = load_parameter_file(CONFIG_DIR / f'experiment_{task}.yaml')
    for section, name, value in overrides:
        *groups, leaf = name.split('.')
        target = sections[section]
        for group in groups:
            target = target.setdefault(group, {})
        if isinstance(target.get(leaf), float) and type(value) is int:
            value = float(value)
        target[leaf] = value
    return sections


def run_ros(task, method, demos, seed, env_steps, run_dir: Path, overrides=()):
    """
    Run one cell through the node suite; return its evaluation rows and resumes (load_rows).

    The runner's settings (timeouts, domain) come from the experiment file's own section, as
    `csil-ros experiment` takes them. A learner that diverged leaves its diverged.json and
    exits 1; that is raised as FloatingPointError, as the reference loop raises it.
    """
    sections = experiment_sections(task, overrides)
    sections['learner'].update({'method': method, 'seed': seed})
    sections['sim_bridge']['seed'] = seed
    sections['replay']['demo_episodes'] = demos
    if env_steps:
        sections['policy']['max_env_steps'] = env_steps
    settings = settings_from(sections.get('experiment', {}))
    diverged = run_paths(str(run_dir / 'learner'))['diverged']
    diverged.unlink(missing_ok=True)  # an earlier attempt's, whose marker was removed
    try:
        Experiment(sections, settings, run_dir, progress=False).run()
    except ExperimentError as error:
        if error.node == 'learner' and diverged.is_file():
            raise FloatingPointError(json.loads(diverged.read_text())['error']) from error
        raise
    return load_rows(run_dir)


def run_reference(task, method, demos, seed, env_steps, run_dir: Path, overrides=()):
    """Run one cell in the single-process reference loop, from the same parameter file."""
    config = reference_config(task, method, demos, seed, env_steps, run_dir, overrides)
    run(config, run_dir, resume=True, progress=False)
    return load_rows(run_dir)


def reference_config(task, method, demos, seed, env_steps, run_dir: Path,
                     overrides=()) -> ReferenceConfig:
    """
    Return one cell's ReferenceConfig from the task's experiment file (env_steps 0: its budget).

    The bags are imported through the replay node's contract into run_dir once.
    """
    check_reference_overrides(overrides)
    sections = experiment_sections(task, overrides)
    learner = {key: value for key, value in sections['learner'].items()
               if key in REFERENCE_LEARNER_KEYS and key != 'min_online_transitions'}
    learner.update({'method': method, 'seed': seed, 'torch_threads': 1, 'replay': {
        **learner.get('replay', {}),
        'min_online_transitions': sections['learner'].get('min_online_transitions', 10000)}})
    policy, replay = sections['policy'], sections['replay']
    run_dir.mkdir(parents=True, exist_ok=True)
    demo_file = run_dir / 'imported_demos.safetensors'
    if not demo_file.is_file():  # the same bags, through the same contract, as the replay node
        contract = load_contract(config_file(replay['contract'], 'contracts'))
        imported, _, _ = import_demonstrations([str(data_path(b)) for b in replay['bags']],
                                               contract, progress=False)
        imported.save(demo_file)
    return ReferenceConfig(
        task=task, method=method, seed=seed, demo_episodes=demos, demos=str(demo_file),
        env_steps=env_steps or policy['max_env_steps'], eval_every=policy['eval_every_steps'],
        eval_episodes=policy['eval_episodes'], learner=learner_config_from_dict(learner))


def load_rows(run_dir: Path, name: str = 'metrics.json') -> tuple:
    """
    Return a run's evaluation rows, BC's level first (env_steps 0), and its resume steps.

    name: metrics.json (a finished run) or progress.json (the reference loop's evaluations so
    far). The experiment runner's first evaluation is BC's; the reference loop keeps BC's level
    apart ('bc'), so it is put in front. The resume steps are the env steps at which a
    reference-loop run was resumed in online collection ([] for none, or none recorded).
    """
    metrics = json.loads((run_dir / name).read_text())
    rows, resumed = metrics['evaluations'], metrics.get('resumed_at_steps', [])
    if rows and rows[0]['env_steps'] == 0:
        return rows, resumed
    bc = metrics['bc']
    return [{'env_steps': 0, 'eval_success_rate': bc['success_rate'],
             'eval_return_mean': bc['return_mean'], 'eval_return_std': bc['return_std']}
            ] + rows, resumed
