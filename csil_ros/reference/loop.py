"""
The single-process reference loop: demonstrations, BC, critic pretraining, online CSIL.

No ROS transport: it is how the algorithm's quality is judged apart from the node suite.
Resumable: a run folder with a checkpoint continues where it stopped (at an episode start).
With action chunks (`--chunk H`, learner.policy.chunk) the policy emits H actions that
collection and evaluation execute open loop; the learner gets chunk transitions of the
demonstrations and of the online steps (csil_ros/core/chunks.py).

    csil-ros reference --config config/reference_push.yaml [--method sqil] [--seed 1]
"""

import argparse
from dataclasses import asdict, dataclass, field
import json
from pathlib import Path
import sys
import time

from csil_ros.core.checkpoint import load_checkpoint, save_checkpoint
from csil_ros.core.chunks import (ActionQueue, check_chunk, chunk_action_dim,
                                  chunk_demonstrations, ChunkAssembler)
from csil_ros.core.config import (GAUSSIAN_KINDS, learner_config_from_dict, LearnerConfig,
                                  METHODS)
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.learning import Learner, metrics_to_floats
from csil_ros.core.runtime import host_numerics
from csil_ros.core.stop_request import RunStopped, StopRequest
from csil_ros.reference import results
from csil_ros.reference.rollouts import collect_demonstrations, evaluate
import numpy as np
from sim_bridge.tasks import DEFAULT_TASK, make_expert, make_task, TASK_NAMES
import torch
from tqdm import tqdm
import yaml

EVAL_SEED_OFFSET = 1_000_000  # evaluation episodes never reuse demonstration or training seeds
# Command-line options that set a learner field: option -> (section or None, field).
LEARNER_OVERRIDES = {'threads': (None, 'torch_threads'), 'device': (None, 'device'),
                     'chunk': ('policy', 'chunk')}


@dataclass
class ReferenceConfig:
    """One reference-loop run."""

    task: str = DEFAULT_TASK
    method: str = 'csil'
    seed: int = 0
    demo_episodes: int = 10  # expert episodes, or the first N of the demonstration file
    demos: str = ''  # a DemonstrationSet file; empty: roll out the task's expert
    policy: str = ''  # a pretrained policy (safetensors bytes) instead of BC
    env_steps: int = 20_000  # online budget, including the BC-collected warm-up
    eval_every: int = 2_000
    eval_episodes: int = 20
    checkpoint_every: int = 5_000
    # Online actions are tanh(loc + exploration_scale * std * eps) of the actor; 1 samples the
    # actor itself (the reference). pi_BC's std is ~0.03 on push, too little action variety
    # for the critic to learn how actions matter; the learner is off-policy either way.
    exploration_scale: float = 1.0
    run_dir: str = ''  # empty: runs/reference/<task>-<method>-s<seed>
    learner: LearnerConfig = field(default_factory=LearnerConfig)


def load_config(path: str, overrides: dict) -> ReferenceConfig:
    """Read a YAML run config (optional) and apply command-line overrides."""
    values = {}
    if path:
        with open(path) as handle:
            values = yaml.safe_load(handle) or {}
    learner_values = values.pop('learner', {}) or {}
    known = set(ReferenceConfig.__dataclass_fields__) - {'learner'}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f'unknown keys in {path}: {unknown}; known: {sorted(known)}')
    values.update({k: v for k, v in overrides.items() if v is not None and k in known})
    for key in ('method', 'seed'):
        if key in values:
            learner_values[key] = values[key]
    config = ReferenceConfig(**values, learner=learner_config_from_dict(learner_values))
    if config.task not in TASK_NAMES:
        raise ValueError(f'unknown task {config.task!r}; known: {", ".join(TASK_NAMES)}')
    for key, (section, name) in LEARNER_OVERRIDES.items():
        if overrides.get(key) is not None:
            target = getattr(config.learner, section) if section else config.learner
            setattr(target, name, overrides[key])
    check_chunk(config.learner.policy.chunk)
    kind = config.learner.policy.kind
    if config.exploration_scale != 1.0 and kind not in GAUSSIAN_KINDS:
        raise ValueError(f'exploration_scale {config.exploration_scale} widens a tanh-Gaussian '
                         f'policy (kinds {", ".join(GAUSSIAN_KINDS)}); a {kind} policy has no '
                         f'single std to widen: leave exploration_scale at 1')
    return config


def _demonstrations(config: ReferenceConfig, env):
    if config.demos:
        demos = DemonstrationSet.load(config.demos)
        return demos.first_episodes(min(config.demo_episodes, demos.num_episodes)), None
    expert = make_expert(config.task, env)
    return collect_demonstrations(env, expert, config.demo_episodes, config.seed * 1000,
                                  config.task)


class ReferenceRun:
    """State of one run: env, learner, evaluation history, counters."""

    def __init__(self, config: ReferenceConfig, run_dir: Path, progress: bool = True):
        self.config, self.run_dir, self.progress = config, run_dir, progress
        self.env = make_task(config.task)
        self.eval_env = make_task(config.task)
        self.success_task = bool(getattr(self.env.unwrapped, 'has_success', False))
        self.demos, demo_stats = _demonstrations(config, self.env)
        self.demos.save(run_dir / 'demos.safetensors')
        self.demo_stats = demo_stats
        obs_dim, action_dim = self.demos.obs_dim, self.demos.action_dim
        chunk = config.learner.policy.chunk
        self.learner = Learner(obs_dim, chunk_action_dim(action_dim, chunk), config.learner,
                               chunk_demonstrations(self.demos, chunk))
        # Online steps -> chunk transitions. The task reward is stored for SAC only: the
        # coherent methods compute theirs from the reward model, SQIL's is 1/0 by origin.
        self.chunks = ChunkAssembler(chunk, obs_dim, action_dim, config.learner.finetune.discount)
        self.actions = ActionQueue(action_dim)  # the running chunk of the collecting policy
        self.env_steps, self.history, self.bc_level, self.wall_offset = 0, [], None, 0.0
        self.next_phase = 'bc'  # then 'critic_pretrain' (coherent methods), then 'online'
        # Steps at which online collection was resumed: a resume starts a fresh episode, so the
        # run is not the uninterrupted one; the aggregates say which seeds were resumed.
        self.resumed_at, self._restored_online = [], False

    def _explore(self, obs):
        scale = self.config.exploration_scale
        if scale == 1.0:
            return self.learner.act(obs)
        learner = self.learner
        with torch.no_grad():
            dist = learner.policy(torch.as_tensor(obs, dtype=torch.float32, device=learner.device))
            eps = torch.randn(dist.loc.shape, generator=learner.generator, device=learner.device)
            return torch.tanh(dist.loc + scale * dist.scale * eps).cpu().numpy()

    def _evaluate(self):
        return evaluate(self.eval_env, lambda o: self.learner.act(o, deterministic=True),
                        self.config.eval_episodes, EVAL_SEED_OFFSET + self.config.seed * 1000)

    def pretrain(self):
        """
        Phase 1 (or a given policy), BC evaluation, then Phase 2 for coherent methods.

        Each finished phase is checkpointed, and so is a phase stopped by SIGINT/SIGTERM (seen
        when the phase logs, every 500 steps): the rerun continues it from that step with its
        optimiser, ending as if never stopped. A crash in critic pretraining keeps BC and the
        rerun starts Phase 2 again.
        """
        if self.next_phase == 'online':
            return
        log = results.PretrainLog(self.run_dir / 'pretrain.csv', self._kept_pretrain_rows())
        with StopRequest() as stop:
            try:
                if self.next_phase == 'bc':
                    self._pretrain_policy(log.writer('bc'), stop)
                if self.next_phase == 'critic_pretrain':
                    self.learner.pretrain_critic(
                        progress=self.progress,
                        on_metrics=self._stoppable(log.writer('critic_pretrain'), stop))
                    self.next_phase = 'online'
                    self.save_checkpoint()
            except RunStopped:
                self.save_checkpoint()  # the phase in progress, resumable at its last log
                raise
            finally:
                log.close()

    def _kept_pretrain_rows(self) -> dict:
        """Return {phase: rows below this step, None for all} that a resume keeps."""
        phase = self.learner.phase
        done = phase.done if phase is not None else 0
        if self.next_phase == 'bc':  # a given policy replaces the stopped BC and its rows
            return {'bc': 0 if self.config.policy else done}
        return {'bc': None, 'critic_pretrain': done}

    def resume_point(self) -> str:
        """Say where a restored run goes on: a pretraining phase's step or the online step."""
        if self.next_phase == 'online':
            return f'step {self.env_steps}'
        name = 'BC' if self.next_phase == 'bc' else 'critic pretraining'
        phase = self.learner.phase
        done = f' step {phase.done} of {phase.steps}' if phase is not None else ' its start'
        return name + done + (' (BC kept)' if self.next_phase == 'critic_pretrain' else '')

    def _pretrain_policy(self, on_metrics, stop):
        if self.config.policy:
            dropped = self.learner.load_policy(Path(self.config.policy).read_bytes())
            if dropped is not None:
                self._log(f'the given policy replaces BC, stopped at step {dropped.done} of '
                          f'{dropped.steps}')
        elif self.config.method != 'sac':
            self.learner.pretrain_policy(progress=self.progress,
                                         on_metrics=self._stoppable(on_metrics, stop, 'BC'))
        self.bc_level = self._evaluate()
        self._log(f'BC policy: {self._score(self.bc_level)}')
        self._write_progress()
        if self.config.method != 'bc':
            self.learner.start_finetuning()
        self.next_phase = 'critic_pretrain' if self.learner.coherent else 'online'
        self.save_checkpoint()

    def _stoppable(self, on_metrics, stop, phase='critic pretraining'):
        def write(step, metrics):
            on_metrics(step, metrics)
            if stop:
                raise RunStopped(stop.signum, self.env_steps, self.config.env_steps,
                                 self.run_dir, phase, self.learner.phase.done,
                                 self.learner.phase.steps)
        return write

    def _score(self, evaluation):
        if self.success_task:
            return f'success {evaluation["success_rate"]:.2f}'
        return f'return {evaluation["return_mean"]:.1f} +- {evaluation["return_std"]:.1f}'

    def _log(self, text):
        tqdm.write(text) if self.progress else print(text, flush=True)

    def train(self):
        """
        Online interaction, one update per environment step, periodic evaluation.

        SIGINT or SIGTERM stops it after the current step with a checkpoint (RunStopped).
        """
        cfg, start = self.config, time.time() - self.wall_offset
        if self._restored_online and self.env_steps < cfg.env_steps:
            self.resumed_at.append(self.env_steps)
            self._write_progress()  # a stop before the next evaluation keeps it too
        self._restored_online = False
        obs, _ = self.env.reset(seed=cfg.seed * 1000 + 500_000 + self.env_steps)
        bar = tqdm(total=cfg.env_steps, initial=self.env_steps, desc=f'{cfg.method} online',
                   unit='step', disable=not self.progress, mininterval=1.0)
        metrics, episode, step = {}, 0, 0
        self.actions.clear()
        # Updates start after min_online_transitions environment steps, as the node suite's
        # rate limiter counts them (chunk transitions are fewer: windows cut by time limits).
        warm_up = max(1, cfg.learner.replay.min_online_transitions)
        with StopRequest() as stop:
            while self.env_steps < cfg.env_steps and not stop:
                action = self.actions.pop()
                if action is None:
                    action = self.actions.start(self._explore(obs))
                next_obs, reward, terminated, truncated, _ = self.env.step(action)
                chunks = self.chunks.add([0], [episode], [step], [obs], [action], [reward],
                                         [next_obs], [terminated], [truncated])
                if len(chunks):
                    self.learner.online_replay.add(chunks.observation, chunks.action,
                                                   chunks.reward, chunks.next_observation,
                                                   chunks.terminal)
                obs, step = next_obs, step + 1
                if terminated or truncated:
                    obs, _ = self.env.reset()
                    self.actions.clear()
                    episode, step = episode + 1, 0
                self.env_steps += 1
                bar.update(1)
                if self.env_steps >= warm_up and len(self.learner.online_replay):
                    metrics = self.learner.update()
                if self.env_steps % cfg.eval_every == 0 or self.env_steps == cfg.env_steps:
                    self._record(self._evaluate(), time.time() - start, metrics)
                    bar.set_postfix_str(self._score(self.history[-1]['evaluation']))
                if self.env_steps % cfg.checkpoint_every == 0:
                    self.wall_offset = time.time() - start
                    self.save_checkpoint()
        bar.close()
        self.wall_offset = time.time() - start
        if stop:
            self.save_checkpoint()
            raise RunStopped(stop.signum, self.env_steps, cfg.env_steps, self.run_dir)

    def _record(self, evaluation, wall_s, metrics):
        row = {'env_steps': self.env_steps, 'updates': self.learner.counters['updates'],
               'wall_s': round(wall_s, 2), 'eval_return_mean': evaluation['return_mean'],
               'eval_return_std': evaluation['return_std'],
               'eval_success_rate': evaluation['success_rate'],
               'policy_version': self.learner.counters['updates'], 'evaluation': evaluation,
               'learner': metrics_to_floats(metrics) if metrics else {}}
        self.history.append(row)
        self._write_progress()
        self._log(f'step {self.env_steps}: {self._score(evaluation)} '
                  f'({row["updates"]} updates, {wall_s:.0f} s)')

    def _write_progress(self):
        results.write_progress(self.run_dir, self.bc_level, self.history, self.config.env_steps,
                               self.resumed_at)

    def save_checkpoint(self):
        """Write learner (with online replay) and loop state atomically."""
        state = {'learner': self.learner.state_dict(include_replay=True),
                 'loop': {'env_steps': self.env_steps, 'wall_offset': self.wall_offset,
                          'history': json.dumps(self.history),
                          'bc_level': json.dumps(self.bc_level),
                          'next_phase': self.next_phase,
                          'resumed_at': json.dumps(self.resumed_at)}}
        save_checkpoint(self.run_dir / 'checkpoint.pt', state)

    def restore(self, state):
        """Resume from a checkpoint written by save_checkpoint."""
        self.learner.load_state_dict(state['learner'])
        loop = state['loop']
        self.env_steps, self.wall_offset = int(loop['env_steps']), float(loop['wall_offset'])
        self.history = json.loads(loop['history'])
        self.bc_level = json.loads(loop['bc_level'])
        # Checkpoints from before phase checkpoints were written only after pretraining.
        self.next_phase = loop.get('next_phase', 'online')
        self.resumed_at = json.loads(loop.get('resumed_at', '[]'))  # older: none recorded
        self._restored_online = self.next_phase == 'online' and self.env_steps > 0
        self._write_progress()  # a run started before progress.json existed gets one here

    def finish(self) -> dict:
        """Write metrics, the learning curve and the final policy; return the summary."""
        final = self.history[-1]['evaluation'] if self.history else self.bc_level
        summary = {'task': self.config.task, 'method': self.config.method,
                   'seed': self.config.seed, 'demo_episodes': self.demos.num_episodes,
                   'demo_transitions': len(self.demos.observation),
                   'env_steps': self.env_steps, 'updates': self.learner.counters['updates'],
                   'wall_s': round(self.wall_offset, 1), 'success_task': self.success_task,
                   'bc': self.bc_level, 'final': final, 'resumed_at_steps': self.resumed_at,
                   'numerics': host_numerics(self.learner.device, getattr(
                       self.learner.policy, 'variance_dtype', None)),
                   'config': _jsonable(self.config)}
        if self.demo_stats:
            summary['expert_success_rate'] = float(np.mean([s['success']
                                                            for s in self.demo_stats]))
        results.write_metrics(self.run_dir, self.history, summary)
        if self.history:
            results.plot_learning_curve(
                self.run_dir / 'learning_curve.png', self.history, self.bc_level,
                f'{self.config.task}: {self.config.method}, {self.demos.num_episodes} demos, '
                f'seed {self.config.seed}', self.success_task,
                self.config.learner.replay.min_online_transitions)
        (self.run_dir / 'policy.safetensors').write_bytes(
            self.learner.export_policy(self.learner.counters['updates']))
        # The marker a node-suite run's summary.json carries: `bench sample-efficiency` takes
        # a folder holding it as finished, so a `csil-ros reference` run aggregates as it is.
        (self.run_dir / 'summary.json').write_text(json.dumps({'complete': True}))
        return summary


def _jsonable(config: ReferenceConfig) -> dict:
    values = asdict(config)
    return json.loads(json.dumps(values, default=list))


def run(config: ReferenceConfig, run_dir: Path, resume: bool = True,
        progress: bool = True) -> dict:
    """Run (or resume) one reference experiment and return its summary."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / 'summary.json').unlink(missing_ok=True)  # complete again only when it finishes
    (run_dir / 'config.yaml').write_text(yaml.safe_dump(_jsonable(config), sort_keys=False))
    torch.manual_seed(config.seed)
    experiment = ReferenceRun(config, run_dir, progress)
    checkpoint = run_dir / 'checkpoint.pt'
    if resume and checkpoint.exists():
        experiment.restore(load_checkpoint(checkpoint))
        experiment._log(f'resumed {run_dir} at {experiment.resume_point()}')
    experiment.pretrain()
    if config.method != 'bc':
        experiment.train()
        experiment.save_checkpoint()
    return experiment.finish()


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='csil-ros reference', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--config', default='',
                        help='YAML run config (config/reference_*.yaml; reference_reach.yaml '
                        "is the default experiment's learner; none: the paper's constants)")
    parser.add_argument('--task', choices=TASK_NAMES)
    parser.add_argument('--method', choices=METHODS)
    parser.add_argument('--seed', type=int)
    parser.add_argument('--demo-episodes', dest='demo_episodes', type=int)
    parser.add_argument('--demos', help='demonstration set file (from import-demos)')
    parser.add_argument('--policy', help='pretrained policy file instead of BC')
    parser.add_argument('--env-steps', dest='env_steps', type=int)
    parser.add_argument('--eval-every', dest='eval_every', type=int)
    parser.add_argument('--eval-episodes', dest='eval_episodes', type=int)
    parser.add_argument('--exploration-scale', dest='exploration_scale', type=float,
                        help='multiplies the actor std when acting online (1: the actor)')
    parser.add_argument('--chunk', type=int,
                        help='actions per policy call, executed open loop (learner.policy.chunk)')
    parser.add_argument('--run-dir', dest='run_dir')
    parser.add_argument('--threads', type=int, help='torch CPU threads (0: one per core)')
    parser.add_argument('--device', help='cpu or cuda[:N]')
    parser.add_argument('--fresh', action='store_true',
                        help='ignore an existing checkpoint in the run folder')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')
    return parser


def main(argv=None) -> int:
    """Entry point of `csil-ros reference` and `ros2 run csil_ros reference_loop`."""
    args = build_parser().parse_args(argv)
    try:
        config = load_config(args.config, vars(args))
    except (OSError, ValueError, TypeError) as err:
        print(f'csil-ros reference: {err}', file=sys.stderr)
        return 2
    run_dir = Path(config.run_dir or
                   f'runs/reference/{config.task}-{config.method}-s{config.seed}')
    try:
        summary = run(config, run_dir, resume=not args.fresh, progress=not args.no_progress)
    except RunStopped as stopped:
        print(f'csil-ros reference: {stopped}', file=sys.stderr)
        return stopped.exit_code
    print(f'BC: {summary["bc"]}\nfinal ({summary["method"]}): {summary["final"]}\n'
          f'run folder: {run_dir}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
