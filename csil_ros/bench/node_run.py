"""
A finished node-suite run folder rebuilt offline, for `bench paired-eval`.

A run of the experiment runner (`csil-ros experiment`, `bench sample-efficiency --transport ros`)
keeps the nodes' parameters in config.yaml (one `/**/<node>` section each) and the learner's
checkpoint in learner/checkpoint.pt; it keeps no demonstration file, because the replay node
imports them from the bags at start. This rebuilds the learner from the learner's parameters,
the demonstrations as the replay node imports them (the same bags, contract and episode count)
and the checkpoint, so a node-suite run can be evaluated like a reference-loop run.
"""

from dataclasses import dataclass
from pathlib import Path

from csil_ros.core.checkpoint import load_checkpoint
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.learning import Learner
from csil_ros.experiment.config_files import check_parameters, flat_parameters
from csil_ros.nodes import learner_parameters, replay_node
from sim_bridge.tasks import make_task
import yaml


@dataclass
class NodeRunConfig:
    """What the benches read of a run's configuration (the reference loop's names)."""

    task: str  # the sim_bridge task the run was collected on
    seed: int  # the learner's seed
    method: str  # the learner's method


@dataclass
class NodeRun:
    """A node-suite run rebuilt from its folder: what `bench paired-eval` reads of a run."""

    config: NodeRunConfig
    learner: Learner  # restored from learner/checkpoint.pt, on the CPU
    demos: DemonstrationSet  # imported as the replay node imported them
    success_task: bool  # the task reports success (a rate), else a normalised return


def node_parameters(run_dir: Path) -> dict:
    """Return {node name: its ros__parameters} of a node-suite run, or {} for another folder."""
    path = Path(run_dir) / 'config.yaml'
    if not path.is_file():
        return {}
    sections = yaml.safe_load(path.read_text()) or {}
    if not all(str(key).startswith('/**/') for key in sections):
        return {}
    return {key[len('/**/'):]: value.get('ros__parameters', {})
            for key, value in sections.items()}


def with_defaults(table: dict, given: dict) -> dict:
    """Return every parameter of a node's table: the run's value, else the declared default."""
    values = flat_parameters(given)
    return {name: values.get(name, spec[0]) for name, spec in table.items()}


def restored_node_run(run_dir: Path) -> NodeRun:
    """Return the run rebuilt from config.yaml, its bags and learner/checkpoint.pt."""
    params = node_parameters(run_dir)
    missing = {'learner', 'replay', 'sim_bridge'} - set(params)
    if missing:
        raise ValueError(f'{run_dir} is not a node-suite run: its config.yaml has no '
                         f'{sorted(missing)} section')
    check_parameters({node: params[node] for node in ('learner', 'replay')})
    learner_values = with_defaults(learner_parameters.PARAMETERS, params['learner'])
    learner_values['device'] = 'cpu'  # one batch of rollouts: a run trained on a GPU too
    config = learner_parameters.learner_config(learner_values)
    if config.policy.chunk != 1:
        raise ValueError(f'policy.chunk is {config.policy.chunk}: the paired evaluation rolls '
                         'out single-step actions (chunk 1)')
    checkpoint = Path(run_dir) / 'learner' / 'checkpoint.pt'
    if not checkpoint.is_file():
        raise ValueError(f'{run_dir}: no learner checkpoint at {checkpoint}')
    replay_values = with_defaults(replay_node.PARAMETERS, params['replay'])
    demos, _, obs_dim, action_dim = replay_node.load_demonstrations(replay_values.get)
    if demos is None:
        raise ValueError(f'{run_dir}: the replay node had no demonstrations (bags or a set)')
    state = load_checkpoint(checkpoint)
    learner = Learner(obs_dim, action_dim, config, demos)
    learner.load_state_dict(state['learner'])
    task = params['sim_bridge'].get('task', '')
    env = make_task(task)
    success_task = bool(getattr(env.unwrapped, 'has_success', False))
    env.close()
    return NodeRun(NodeRunConfig(task, int(config.seed), config.method), learner, demos,
                   success_task)
