"""
One experiment from one parameter file: start every node, watch them, evaluate, write the run.

The parameter file is a ROS 2 parameters file with one section per node (`sim_bridge`, `policy`,
`replay`, `learner`) and the runner's own `experiment` section. The runner writes the file it
actually used into the run folder, with the sections keyed `/**/<node>` so they reach nodes in
any robot namespace, and the run-specific paths filled in; every node is started with
`--ros-args --params-file <that file>`.
"""

from dataclasses import dataclass, field
import json
import os
from pathlib import Path
import shutil
import signal
import time

from csil_ros.experiment.monitor import ExperimentMonitor
from csil_ros.experiment.processes import NodeSpec, ProcessGroup
from csil_ros.nodes.messages import EPISODES_TOPIC
from csil_ros.reference import results
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sim_bridge.tasks import DEFAULT_TASK, make_task
from tqdm import tqdm
import yaml

NODE_MODULES = {
    'sim_bridge': 'sim_bridge.node',
    'policy': 'csil_ros.nodes.policy_node',
    'replay': 'csil_ros.nodes.replay_node',
    'learner': 'csil_ros.nodes.learner_node',
}
POLL_S = 0.1  # spin granularity of the runner's loop
SETTLE_QUIET_S = 2.5  # counts unchanged this long (> the replay's 1 s status period) = settled
SETTLE_TIMEOUT_S = 30.0  # give up settling after this long (the summary says what it saw)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


class ExperimentError(RuntimeError):
    """The experiment could not run to its end (a node died, a timeout); the message says why."""

    def __init__(self, text: str, node: str = None):
        """Say why; `node`: the node whose death ended the run, if one did."""
        super().__init__(text)
        self.node = node


class ExperimentInterrupted(ExperimentError):
    """SIGINT or SIGTERM reached the runner: every node was stopped."""


def _setting(default, doc):
    return field(default=default, metadata={'doc': doc})


@dataclass
class ExperimentSettings:
    """The runner's own section (`experiment:`) of the parameter file; `doc` says the unit."""

    robots: int = _setting(1, 'bridge + policy pairs (1 .. 16); namespaces /robot_0, /robot_1, '
                           '... when more than one')
    domain_id: int = _setting(0, 'ROS_DOMAIN_ID of every process (0 .. 232); 0 = 1 + the '
                              "runner's pid modulo 99")
    run_dir: str = _setting('', "run folder; '' = runs/experiment/<name>-<method>-s<seed>, "
                            'name = the parameter file name without experiment_ and .yaml')
    timeout_s: float = _setting(3600.0, 's, wall-clock limit of the whole run')
    wall_budget_s: float = _setting(0.0, 's: end the run after this long even before '
                                    'max_env_steps (a soak): the bridges are stopped first, the '
                                    'counts settle, and the run ends complete with the '
                                    'evaluations reached; 0 = run to max_env_steps')
    startup_timeout_s: float = _setting(600.0, 's until the first weights must be active '
                                        '(BC pretraining included)')
    shutdown_timeout_s: float = _setting(30.0, 's the nodes get to exit after SIGINT before '
                                         'SIGKILL')
    localhost_only: bool = _setting(True, 'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST for every '
                                    'process (false: the network decides)')

    def __post_init__(self):
        """Validate the fields."""
        if not 1 <= self.robots <= 16:
            raise ValueError(f'experiment.robots must be in 1..16, got {self.robots}')
        if not 0 <= self.domain_id <= 232:
            raise ValueError(f'experiment.domain_id must be in 0..232, got {self.domain_id}')
        for name in ('timeout_s', 'startup_timeout_s', 'shutdown_timeout_s'):
            if getattr(self, name) <= 0:
                raise ValueError(f'experiment.{name} must be > 0')
        if self.wall_budget_s < 0:
            raise ValueError('experiment.wall_budget_s must be >= 0')


def _section(raw: dict, node: str) -> dict:
    section = raw.get(node) or {}
    return dict(section.get('ros__parameters') or {})


def load_parameter_file(path: Path) -> dict:
    """Read an experiment parameter file into {section: parameters}, naming unknown sections."""
    raw = yaml.safe_load(Path(path).read_text()) or {}
    unknown = sorted(set(raw) - set(NODE_MODULES) - {'experiment'})
    if unknown:
        raise ValueError(f'{path}: unknown sections {unknown}; known: experiment, '
                         f'{", ".join(NODE_MODULES)}')
    return {name: _section(raw, name) for name in ['experiment', *NODE_MODULES]}


def default_run_dir(sections: dict, parameter_file: Path) -> Path:
    """
    Return runs/experiment/<name>-<method>-s<seed> for a parameter file and its sections.

    The name is the file's (config/experiment_push.yaml: push), not the task's, so that two
    experiments on one task (reach_narrow, reach_narrow_d5) do not clear each other's folder.
    """
    name = parameter_file.stem.removeprefix('experiment_')
    method = sections['learner'].get('method', 'csil')
    seed = sections['learner'].get('seed', 0)
    return Path('runs') / 'experiment' / f'{name}-{method}-s{seed}'


def resolved_parameters(sections: dict, run_dir: Path) -> dict:
    """Return the parameters file the nodes get: run paths filled in, sections for any ns."""
    sections = {name: dict(values) for name, values in sections.items()}
    sections['replay']['store_dir'] = str(run_dir / 'replay')
    sections['learner']['run_dir'] = str(run_dir / 'learner')
    namespaces = robot_namespaces(int(sections['experiment'].get('robots', 1)))
    sections['learner']['episode_topics'] = [f'{ns}/{EPISODES_TOPIC}' for ns in namespaces]
    sections['policy']['pace_robots'] = len(namespaces)
    return {f'/**/{name}': {'ros__parameters': sections[name]} for name in NODE_MODULES}


def robot_namespaces(robots: int) -> list:
    """Return the robots' namespaces: the root for one robot, /robot_0 ... for several."""
    return [f'/robot_{k}' for k in range(robots)] if robots > 1 else ['']


def domain_for(settings: ExperimentSettings) -> int:
    """Return the experiment's ROS domain: the configured one, or 1 + pid % 99."""
    return settings.domain_id or 1 + os.getpid() % 99


class Experiment:
    """Starts the processes of one experiment, follows it to its end, and writes the run."""

    def __init__(self, sections: dict, settings: ExperimentSettings, run_dir: Path,
                 progress: bool = True):
        """Prepare the run folder and the resolved parameter file (nothing starts yet)."""
        self.sections, self.settings, self.run_dir = sections, settings, run_dir
        self.progress = progress
        policy = sections['policy']
        self.budget = int(policy.get('max_env_steps', 0))
        self.eval_episodes = int(policy.get('eval_episodes', 0))
        if self.budget <= 0 or self.eval_episodes <= 0:
            raise ValueError('policy.max_env_steps and policy.eval_episodes must be > 0 in an '
                             'experiment: they define its end and its measurements')
        self.task = sections['sim_bridge'].get('task', DEFAULT_TASK)  # the bridge's default
        self.method = sections['learner'].get('method', 'csil')
        self.success_task = bool(getattr(make_task(self.task).unwrapped, 'has_success', False))
        run_dir.mkdir(parents=True, exist_ok=True)
        self.params_file = run_dir / 'config.yaml'
        self.params_file.write_text(yaml.safe_dump(resolved_parameters(sections, run_dir),
                                                   sort_keys=False))
        self.domain_id = domain_for(settings)
        ros_env = {'ROS_DOMAIN_ID': str(self.domain_id)}
        if settings.localhost_only:
            ros_env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.ros_env = ros_env
        self.group = ProcessGroup(run_dir / 'logs', ros_env)
        self.namespaces = robot_namespaces(settings.robots)
        self.ended_by = None  # 'env_steps', 'wall_budget', 'interrupted' or 'error'

    def _start_nodes(self):
        base = ['--params-file', str(self.params_file)]
        self.group.start(NodeSpec('replay', NODE_MODULES['replay'], base))
        self.group.start(NodeSpec('learner', NODE_MODULES['learner'], base))
        bridge_seed = int(self.sections['sim_bridge'].get('seed', 0))
        for k, namespace in enumerate(self.namespaces):
            remap = ['-r', f'__ns:={namespace}'] if namespace else []
            self.group.start(NodeSpec(f'sim_bridge_{k}', NODE_MODULES['sim_bridge'],
                                      base + ['-p', f'seed:={bridge_seed + 1000 * k}'] + remap))
            self.group.start(NodeSpec(f'policy_{k}', NODE_MODULES['policy'],
                                      base + ['-p', f'robot_id:={k}'] + remap))

    def _check_alive(self):
        dead = self.group.dead()
        if dead:
            process = dead[0]
            raise ExperimentError(
                f'node {process.spec.name} {process.exit_text()} (log {process.log_path}); '
                f'its last lines:\n{process.tail()}', process.spec.name)

    def run(self) -> dict:
        """Run to the end of the budget's final evaluation; return the summary."""
        signal.signal(signal.SIGTERM, _raise_interrupt)  # stop the nodes as SIGINT does
        # A process started in the background of a script (`csil-ros experiment &`, nohup, CI)
        # inherits SIGINT ignored; the run must still stop cleanly on SIGINT, as documented.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        os.environ.update(self.ros_env)  # the monitor's middleware reads these at init
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=self.domain_id)
        start = time.monotonic()
        monitor = ExperimentMonitor(self.namespaces, start, time.monotonic, context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(monitor)
        bar = tqdm(total=self.budget * self.settings.robots, unit='step', desc='env steps',
                   disable=not self.progress, dynamic_ncols=True)
        error = None
        try:
            self._start_nodes()
            self._follow(monitor, executor, bar, start)
        except ExperimentError as err:
            error, self.ended_by = err, 'error'
        except KeyboardInterrupt:
            error = ExperimentInterrupted('interrupted (SIGINT or SIGTERM): every node was '
                                          'stopped')
            self.ended_by = 'interrupted'
        finally:
            bar.close()
            exits = self.group.stop(self.settings.shutdown_timeout_s)
            summary = self._write(monitor, exits, time.monotonic() - start, error)
            executor.shutdown()
            monitor.destroy_node()
            rclpy.try_shutdown(context=context)
        if error is not None:
            raise error
        return summary

    def _follow(self, monitor, executor, bar, start):
        robots, shown = self.settings.robots, 0
        while True:
            executor.spin_once(timeout_sec=POLL_S)
            self._check_alive()
            elapsed = time.monotonic() - start
            if elapsed > self.settings.timeout_s:
                raise ExperimentError(f'timeout: {self.settings.timeout_s:g} s passed')
            status = monitor.learner_status
            if (not status.get('weights_version') and not monitor.blocks
                    and elapsed > self.settings.startup_timeout_s):
                raise ExperimentError(
                    f'no weights after {self.settings.startup_timeout_s:g} s (learner phase '
                    f'{status.get("phase", "unknown")!r})')
            collected = sum(monitor.collected.values())
            if collected > shown:
                bar.update(collected - shown)
                shown = collected
            blocks = monitor.complete_blocks(robots, self.eval_episodes)
            bar.set_postfix_str(self._postfix(status, blocks), refresh=False)
            done = bool(blocks) and blocks[-1].env_steps >= self.budget
            budget = self.settings.wall_budget_s
            if done or (budget and elapsed > budget):
                self.ended_by = 'env_steps' if done else 'wall_budget'
                if not done:  # no more steps, so no more transitions: the counts can settle
                    self.group.stop_early({f'sim_bridge_{k}' for k in range(robots)},
                                          self.settings.shutdown_timeout_s)
                self._settle(monitor, executor)
                return

    def _settle(self, monitor, executor):
        """
        After the final evaluation, wait until the replay and the learner agree on the count.

        The policy nodes send nothing more; the counts in the summary are then final, not a
        snapshot taken while transitions were still in flight.
        """
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        last, stable_since = None, time.monotonic()
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=POLL_S)
            self._check_alive()
            replay = monitor.replay_status.get('last_replay_seq')
            learner = monitor.learner_status.get('last_replay_seq')
            if (replay, learner) != last:
                last, stable_since = (replay, learner), time.monotonic()
            elif replay == learner and time.monotonic() - stable_since > SETTLE_QUIET_S:
                return

    def _postfix(self, status, blocks):
        text = (f'{status.get("phase", "starting")}, {status.get("updates", 0)} updates, '
                f'weights v{status.get("weights_version", 0)}')
        if blocks:
            key = 'eval_success_rate' if self.success_task else 'eval_return_mean'
            text += f', eval {blocks[-1].summary(self.settings.robots)[key]:.2f}'
        return text

    def _write(self, monitor, exits, wall_s, error):
        robots = self.settings.robots
        history = [b.summary(robots) for b in monitor.complete_blocks(robots, self.eval_episodes)]
        success_task = self.success_task
        summary = {
            'task': self.task, 'method': self.method, 'robots': robots,
            'env_steps_budget': self.budget * robots, 'wall_s': round(wall_s, 1),
            'complete': error is None, 'error': str(error) if error else None,
            'ended_by': self.ended_by, 'interrupted': isinstance(error, ExperimentInterrupted),
            'failed_node': getattr(error, 'node', None),
            'published_transitions': dict(monitor.published),
            'lost_transitions': monitor.lost(),
            'success_task': success_task, 'domain_id': self.domain_id,
            'bc': history[0] if history else None, 'final': history[-1] if history else None,
            'learner_status': monitor.learner_status, 'replay_status': monitor.replay_status,
            'collection_episodes': dict(monitor.episodes),
            'exit_codes': {name: {'code': code, 'killed': killed}
                           for name, (code, killed) in exits.items()}}
        results.write_metrics(self.run_dir, history, summary)
        if len(history) > 1:
            bc = {'success_rate': history[0]['eval_success_rate'],
                  'return_mean': history[0]['eval_return_mean']}
            results.plot_learning_curve(
                self.run_dir / 'learning_curve.png', history, bc,
                f'{self.task}: {self.method} through the ROS node suite, {robots} robot(s)',
                success_task,
                int(self.sections['learner'].get('min_online_transitions', 0)))
        final_policy = self.run_dir / 'learner' / 'policy.safetensors'
        if final_policy.is_file():
            shutil.copyfile(final_policy, self.run_dir / 'policy.safetensors')
        (self.run_dir / 'summary.json').write_text(json.dumps(summary, indent=2))
        return summary
