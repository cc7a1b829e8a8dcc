"""
Train a SAC expert for a locomotion task with the project's own core; resumable and seeded.

    csil-ros train-expert --task hopper --env-steps 300000 [--seed 0]

Writes, in --out-dir (default sim_bridge/experts): <task>.safetensors (the policy), <task>.json
(expert return mean and std over --eval-episodes deterministic episodes, the random policy's
return for normalised scores, steps, seed, wall time) and <task>_training.csv (evaluations during
training). A checkpoint in --work-dir lets an interrupted run continue where it stopped.

SAC's locomotion curves are not monotone (Hopper here: 2905 at 140k, 1205 at 160k over 5
episodes), so the run also keeps the policy of its best 5-episode evaluation; `--export best`
writes that one instead of the last, evaluated afresh over --eval-episodes (the record says
which was exported and at what step).
"""

import argparse
import csv
import json
from pathlib import Path
import sys
import time

from csil_ros.core.checkpoint import load_checkpoint, save_checkpoint
from csil_ros.core.config import CriticConfig, LearnerConfig, PolicyConfig, ReplayConfig
from csil_ros.core.learning import Learner, metrics_to_floats
from csil_ros.core.stop_request import RunStopped, StopRequest
from csil_ros.reference.rollouts import evaluate
import numpy as np
from sim_bridge.tasks import GYM_IDS, make_task
from sim_bridge.tasks.policy_expert import PolicyExpert
import torch
from tqdm import tqdm

EXPERT_DIR = Path(__file__).resolve().parent / 'experts'
EVAL_SEED = 2_000_000  # evaluation episodes are disjoint from training and demonstration seeds
# The last update's metrics logged with each evaluation: enough to tell a stuck temperature or a
# diverging critic from a slow start.
LOGGED_METRICS = ('temperature', 'q_mean', 'sq_bellman_error', 'actor_log_prob')
CURVE_FIELDS = ('env_steps', 'return_mean', 'return_std', 'wall_s') + LOGGED_METRICS


def sac_config(seed: int, threads: int) -> LearnerConfig:
    """SAC as usually run on Gym MuJoCo: 256-256 MLP actor, twin critics, 10k random steps."""
    return LearnerConfig(
        method='sac', seed=seed, torch_threads=threads, policy=PolicyConfig(kind='mlp'),
        critic=CriticConfig(num_critics=2, per_head_bellman=True),
        replay=ReplayConfig(online_batch_size=256, demo_batch_size=0,
                            min_online_transitions=10_000))


def random_returns(task: str, episodes: int, seed: int) -> dict:
    """Evaluate the uniform random policy (the 0 of normalised scores)."""
    env = make_task(task)
    rng = np.random.default_rng(seed)
    return evaluate(env, lambda obs: rng.uniform(-1.0, 1.0, env.action_space.shape),
                    episodes, EVAL_SEED)


class ExpertTraining:
    """One SAC run: env, learner, counters, evaluation history; checkpointed as a whole."""

    def __init__(self, task: str, seed: int, threads: int, work_dir: Path):
        self.task, self.seed, self.work_dir = task, seed, work_dir
        self.env = make_task(task)
        self.eval_env = make_task(task)
        obs_dim = self.env.observation_space.shape[0]
        action_dim = self.env.action_space.shape[0]
        self.learner = Learner(obs_dim, action_dim, sac_config(seed, threads))
        self.learner.start_finetuning()
        self.rng = np.random.default_rng(seed)
        self.env_steps, self.episodes, self.history, self.wall = 0, 0, [], 0.0
        # The policy of the best training-time evaluation: {'env_steps', 'return_mean',
        # 'policy' (serialised bytes)}; None before the first evaluation.
        self.best = None

    def checkpoint_path(self) -> Path:
        """Return where this run's checkpoint lives."""
        return self.work_dir / f'{self.task}_s{self.seed}_checkpoint.pt'

    def save(self):
        """Checkpoint learner, replay and counters atomically."""
        state = {'learner': self.learner.state_dict(include_replay=True),
                 'loop': {'env_steps': self.env_steps, 'episodes': self.episodes,
                          'wall': self.wall, 'history': json.dumps(self.history)}}
        if self.best is not None:  # bytes as a uint8 tensor: the weights-only loader takes it
            state['best'] = {**self.best, 'policy': torch.frombuffer(
                bytearray(self.best['policy']), dtype=torch.uint8)}
        save_checkpoint(self.checkpoint_path(), state)

    def restore(self):
        """Continue from the checkpoint if there is one; return whether there was."""
        if not self.checkpoint_path().exists():
            return False
        state = load_checkpoint(self.checkpoint_path())
        self.learner.load_state_dict(state['learner'])
        loop = state['loop']
        self.env_steps, self.episodes = int(loop['env_steps']), int(loop['episodes'])
        self.wall, self.history = float(loop['wall']), json.loads(loop['history'])
        if 'best' in state:  # checkpoints written before the best policy was kept have none
            best = state['best']
            self.best = {'env_steps': int(best['env_steps']),
                         'return_mean': float(best['return_mean']),
                         'policy': best['policy'].numpy().tobytes()}
        return True

    def act_deterministic(self, obs):
        """Return the policy's mode for one observation."""
        return self.learner.act(obs, deterministic=True)

    def train(self, env_steps: int, eval_every: int, checkpoint_every: int, progress: bool):
        """
        Interact and update (one update per step after the random warm-up).

        SIGINT or SIGTERM stops it after the current step with a checkpoint (RunStopped).
        """
        start = time.time() - self.wall
        obs, _ = self.env.reset(seed=self.seed * 100_000 + self.episodes)
        warmup = self.learner.config.replay.min_online_transitions
        bar = tqdm(total=env_steps, initial=self.env_steps, desc=f'SAC {self.task}',
                   unit='step', disable=not progress, mininterval=2.0)
        metrics = {}
        with StopRequest() as stop:
            while self.env_steps < env_steps and not stop:
                if self.learner.online_replay.inserted < warmup:
                    action = self.rng.uniform(-1.0, 1.0, self.env.action_space.shape)
                else:
                    action = self.learner.act(obs)
                next_obs, reward, terminated, truncated, _ = self.env.step(action)
                self.learner.online_replay.add(obs, action, reward, next_obs, terminated)
                obs = next_obs
                if terminated or truncated:
                    self.episodes += 1
                    obs, _ = self.env.reset(seed=self.seed * 100_000 + self.episodes)
                self.env_steps += 1
                bar.update(1)
                if self.learner.ready_to_update():
                    metrics = self.learner.update()
                if self.env_steps % eval_every == 0:
                    result = evaluate(self.eval_env, self.act_deterministic, 5, EVAL_SEED)
                    logged = {k: round(v, 4) for k, v in metrics_to_floats(metrics).items()
                              if k in LOGGED_METRICS}
                    self.history.append({'env_steps': self.env_steps,
                                         'return_mean': result['return_mean'],
                                         'return_std': result['return_std'],
                                         'wall_s': round(time.time() - start, 1), **logged})
                    if self.best is None or result['return_mean'] > self.best['return_mean']:
                        self.best = {'env_steps': self.env_steps,
                                     'return_mean': result['return_mean'],
                                     'policy': self.learner.export_policy(
                                         self.learner.counters['updates'])}
                    bar.set_postfix(ret=f'{result["return_mean"]:.0f}')
                    tqdm.write(f'{self.task} step {self.env_steps}: return '
                               f'{result["return_mean"]:.1f} +- {result["return_std"]:.1f} '
                               + ' '.join(f'{k} {v:.3g}' for k, v in logged.items()))
                if self.env_steps % checkpoint_every == 0:
                    self.wall = time.time() - start
                    self.save()
        bar.close()
        self.wall = time.time() - start
        self.save()
        if stop:
            raise RunStopped(stop.signum, self.env_steps, env_steps, self.work_dir)

    def exported_policy(self, which: str):
        """Return (policy bytes, env steps it was trained for) of the 'last' or 'best' policy."""
        if which == 'last':
            return self.learner.export_policy(self.learner.counters['updates']), self.env_steps
        if self.best is None:
            raise ValueError('--export best: this run has no evaluation with a kept policy yet '
                             '(its checkpoint predates keeping one, or no evaluation ran)')
        return self.best['policy'], self.best['env_steps']

    def export(self, out_dir: Path, eval_episodes: int, which: str = 'last'):
        """Write the expert policy, its evaluated returns and the training curve."""
        out_dir.mkdir(parents=True, exist_ok=True)
        policy, policy_steps = self.exported_policy(which)
        expert = evaluate(self.eval_env, PolicyExpert(policy).act, eval_episodes, EVAL_SEED)
        rand = random_returns(self.task, eval_episodes, self.seed)
        (out_dir / f'{self.task}.safetensors').write_bytes(policy)
        summary = {'task': self.task, 'gym_id': GYM_IDS[self.task], 'seed': self.seed,
                   'env_steps': self.env_steps, 'exported': which,
                   'exported_policy_env_steps': policy_steps,
                   'updates': self.learner.counters['updates'],
                   'wall_s': round(self.wall, 1), 'eval_episodes': eval_episodes,
                   'expert_return_mean': expert['return_mean'],
                   'expert_return_std': expert['return_std'],
                   'expert_returns': [round(r, 3) for r in expert['returns']],
                   'random_return_mean': rand['return_mean'],
                   'random_return_std': rand['return_std'], 'torch': torch.__version__}
        (out_dir / f'{self.task}.json').write_text(json.dumps(summary, indent=2) + '\n')
        with open(out_dir / f'{self.task}_training.csv', 'w', newline='') as handle:
            writer = csv.DictWriter(handle, CURVE_FIELDS, restval='')
            writer.writeheader()
            writer.writerows(self.history)
        return summary


def main(argv=None) -> int:
    """Entry point of `csil-ros train-expert` and `ros2 run csil_ros train_expert`."""
    parser = argparse.ArgumentParser(prog='csil-ros train-expert', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--task', required=True, choices=sorted(GYM_IDS))
    parser.add_argument('--env-steps', type=int, default=300_000)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--eval-every', type=int, default=10_000)
    parser.add_argument('--eval-episodes', type=int, default=20)
    parser.add_argument('--checkpoint-every', type=int, default=10_000)
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    parser.add_argument('--out-dir', default=str(EXPERT_DIR))
    parser.add_argument('--work-dir', default='runs/experts', help='checkpoints go here')
    parser.add_argument('--export', choices=('last', 'best'), default='last',
                        help='the last policy, or the one of the best 5-episode evaluation')
    parser.add_argument('--no-progress', action='store_true')
    args = parser.parse_args(argv)
    work_dir = Path(args.work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    run = ExpertTraining(args.task, args.seed, args.threads, work_dir)
    if run.restore():
        print(f'resumed {args.task} at step {run.env_steps}', flush=True)
    try:
        run.train(args.env_steps, args.eval_every, args.checkpoint_every, not args.no_progress)
    except RunStopped as stopped:
        print(f'csil-ros train-expert: {stopped}', file=sys.stderr)
        return stopped.exit_code
    summary = run.export(Path(args.out_dir), args.eval_episodes, args.export)
    print(json.dumps(summary))
    return 0


if __name__ == '__main__':
    sys.exit(main())
