"""
The learner node's worker thread: every torch computation of the learner happens here.

The node's executor keeps serving callbacks (stream rows, requests, status) while this thread
runs the phases of csil_ros.core.learning.Learner:

    BC (or the pretrained policy) -> weights version 1 -> checkpoint -> critic pretraining
    -> checkpoint
    -> updates paced by the rate limiter, weights every N updates or S seconds, checkpoints

Version 1 goes out before critic pretraining so that the robots collect the warm-up with the
BC policy meanwhile. A run stopped inside BC or critic pretraining checkpoints the phase's
steps (core/phases.py) and the restart continues it; one killed in critic pretraining keeps BC
and restarts only that phase. A resumed run skips the finished phases, loads the checkpoint,
and publishes a version above any it published before (the checkpoint's and
policy.safetensors', which is rewritten at every publication). It waits with its updates until
the replay stream has refilled the online replay up to the checkpoint's replay_seq: the online
replay is not in the checkpoint, the replay node holds it durably.

With action chunks (learner.policy.chunk H) the learner's policy emits H * d values; the
demonstrations and the streamed rows reach it as chunk transitions (csil_ros/core/chunks.py),
while rows, the rate limiter and the checkpoint's sizes stay per step.

Nothing here imports ROS: the node passes `publish(data)` and `notify()` callables.
"""

from collections import deque
from dataclasses import dataclass
import json
from pathlib import Path
import threading
import time
import traceback

from csil_ros.core import losses
from csil_ros.core.checkpoint import replace_file, save_checkpoint
from csil_ros.core.chunks import chunk_action_dim, chunk_demonstrations, ChunkAssembler
from csil_ros.core.learning import Learner, metrics_to_floats
from csil_ros.core.serialization import policy_info
from csil_ros.nodes.learner_stream import chunk_rows, EpisodeScores, flag_set, StreamTracker
from csil_ros.nodes.messages import EVALUATION
import torch

RATE_WINDOW_S = 1.0  # updates_per_s and the learner/* scalars are refreshed this often


@dataclass
class WorkerSettings:
    """What the worker takes from the node's parameters."""

    paths: dict  # learner_parameters.run_paths: checkpoint, policy, tensorboard
    pretrained_policy: str  # policy file instead of BC, '' for BC
    publish_every_updates: int  # 0: by time only
    publish_every_s: float  # 0: by update count only
    checkpoint_every_updates: int  # 0: after pretraining and at shutdown only
    metrics_every: int  # TensorBoard period (updates, pretraining steps); pretraining stop checks


class Stopped(Exception):
    """Raised inside a pretraining phase when the node asks the worker to stop."""


def published_version(paths: dict, checkpoint: dict = None) -> int:
    """Return the highest weights version a run folder says was published (0 for none)."""
    version = int(checkpoint['node']['weights_version']) if checkpoint else 0
    if paths['policy'].is_file():
        try:
            version = max(version, policy_info(paths['policy'].read_bytes()).version)
        except ValueError:
            pass  # a torn or foreign file: the checkpoint's version still holds
    return version


class LearnerWorker(threading.Thread):
    """One learner run in a thread; the node reads phase, counts and error from it."""

    def __init__(self, config, demos, settings: WorkerSettings, limiter, publish, notify,
                 logger, resume: dict = None):
        """Prepare the run; start() builds the learner and trains."""
        super().__init__(name='learner_worker', daemon=True)
        self.config, self.demos, self.settings = config, demos, settings
        self.limiter, self.publish, self.notify, self.logger = limiter, publish, notify, logger
        self.resume = resume
        self.obs_dim, self.action_dim = demos.obs_dim, demos.action_dim  # per step (rows)
        self.chunk = config.policy.chunk
        self.chunks = ChunkAssembler(self.chunk, self.obs_dim, self.action_dim,
                                     config.finetune.discount)
        counted = int(resume['node']['replay_seq']) if resume else 0
        self.tracker = StreamTracker(limiter, self._inbox_rows_append, counted)
        self.scores = EpisodeScores(self.obs_dim, self.action_dim)
        self._rows, self._reports = deque(), deque()  # filled by callbacks, drained here
        self._stopping = threading.Event()
        self.phase = 'waiting_for_data' if resume else 'bc'  # resumed: until the refill
        self.weights_version = published_version(settings.paths, resume)
        self.updates_per_s = 0.0
        self.buffer_size = 0
        self.error = None
        self.learner = self.writer = None
        self._pretrained = False  # whether a stop writes the final checkpoint (not mid-phase)
        self._published = (time.monotonic(), -1)  # time, update count of the last weights
        self._rate = (time.monotonic(), limiter.updates)

    def _inbox_rows_append(self, rows):
        self._rows.append(rows)

    def add_report(self, report: dict) -> None:
        """Queue a policy/episodes report (any thread)."""
        self._reports.append(report)

    def stop(self) -> None:
        """Ask the worker to finish: wake it, then it checkpoints and exports (any thread)."""
        self._stopping.set()
        self.limiter.close()

    def run(self):
        """Run the phases; on a clean stop write the final weights and checkpoint."""
        try:
            from torch.utils.tensorboard import SummaryWriter  # slow import, off the main path
            self.writer = SummaryWriter(str(self.settings.paths['tensorboard']))
            self.learner = Learner(self.obs_dim, chunk_action_dim(self.action_dim, self.chunk),
                                   self.config, chunk_demonstrations(self.demos, self.chunk))
            if self.resume:
                self._resume()
            else:
                self._pretrain()
            self._train()
        except Stopped:
            self._checkpoint_phase()
        except Exception as failure:  # the node reports it, exits 1, checkpoints nothing of it
            self.error = traceback.format_exc()
            self.logger.error(f'learner worker failed:\n{self.error}')
            if isinstance(failure, FloatingPointError):  # a non-finite loss: reruns diverge too
                # What the sample-efficiency harness records, as for the reference loop's runs.
                self.settings.paths['diverged'].write_text(json.dumps({'error': str(failure)}))
        finally:
            self._finish()

    def _checkpoint_phase(self):
        """Checkpoint the pretraining phase a stop came in, so that the restart continues it."""
        phase = self.learner.phase if self.learner is not None else None
        if phase is not None and not self._pretrained:
            self._checkpoint(next_phase=phase.name)
            self.logger.info(f'stopped in {phase.name} at step {phase.done} of {phase.steps}: '
                             f'checkpointed, a restart continues it')

    def _finish(self):
        try:
            if self.error is None and self._pretrained:
                if self.learner.counters['updates'] != self._published[1]:
                    self._publish_weights()
                self._checkpoint()
        except Exception:
            self.error = traceback.format_exc()
            self.logger.error(f'final checkpoint failed:\n{self.error}')
        finally:
            if self.writer is not None:
                self.writer.close()

    def _phase_metrics(self, phase):
        def write(step, metrics):
            for name, value in metrics.items():
                self.writer.add_scalar(f'{phase}/{name}', value, step)
            if self._stopping.is_set():
                raise Stopped()
        return write

    def _pretrain(self):
        learner, every = self.learner, self.settings.metrics_every
        if self.settings.pretrained_policy:
            dropped = learner.load_policy(Path(self.settings.pretrained_policy).read_bytes())
            self.logger.info(f'loaded the pretrained policy {self.settings.pretrained_policy}'
                             + (f" instead of the checkpoint's BC ({dropped.done} of "
                                f'{dropped.steps} steps, dropped)' if dropped else ''))
        else:
            learner.pretrain_policy(progress=False, on_metrics=self._phase_metrics('bc'),
                                    log_every=every)
            self.logger.info(f'BC done ({learner.counters["bc_steps"]} steps)')
        if self.config.method != 'bc':
            learner.start_finetuning()
        self._publish_weights()
        if learner.coherent:
            # BC kept: a stop or crash in critic pretraining restarts only that phase.
            self._checkpoint(next_phase='critic_pretrain')
            self._pretrain_critic()
        self._pretrained = True
        self._checkpoint()

    def _pretrain_critic(self):
        learner = self.learner
        self.phase = 'critic_pretrain'
        learner.pretrain_critic(progress=False, log_every=self.settings.metrics_every,
                                on_metrics=self._phase_metrics('critic_pretrain'))
        self.logger.info(f'critic pretraining done '
                         f'({learner.counters["critic_pretrain_steps"]} steps)')

    def _resume(self):
        node = self.resume['node']
        if (int(node['obs_dim']), int(node['action_dim'])) != (self.obs_dim, self.action_dim):
            raise ValueError(f'the checkpoint is for sizes ({node["obs_dim"]}, '
                             f'{node["action_dim"]}), the demonstrations have '
                             f'({self.obs_dim}, {self.action_dim})')
        if int(node.get('chunk', 1)) != self.chunk:
            raise ValueError(f'the checkpoint is for action chunks of {node.get("chunk", 1)}, '
                             f'the config has policy.chunk {self.chunk}')
        self.learner.load_state_dict(self.resume['learner'])
        # Checkpoints from before phase checkpoints were written only after pretraining.
        next_phase, phase = node.get('next_phase', 'online'), self.learner.phase
        where = f' at step {phase.done} of {phase.steps}' if phase is not None else ''
        if next_phase == 'bc':  # stopped in BC: nothing was published yet
            given = bool(self.settings.pretrained_policy)
            self.logger.info(f'resumed in BC{where}, replay_seq {node["replay_seq"]}: '
                             + ('the pretrained policy replaces it' if given else 'BC continues'))
            if not given:
                self.phase = 'bc'
            self._pretrain()
            return
        self.logger.info(f'resumed at update {self.learner.counters["updates"]}, '
                         f'replay_seq {node["replay_seq"]}, weights version '
                         f'{self.weights_version}'
                         + ((', BC kept, critic pretraining ' +
                             (f'continues{where}' if phase is not None else 'restarts'))
                            if next_phase == 'critic_pretrain' else ''))
        self._publish_weights()
        if next_phase == 'critic_pretrain':
            self._pretrain_critic()
            self._checkpoint()
        self._pretrained = True

    def _train(self):
        self.phase = 'waiting_for_data' if self.config.method != 'bc' else 'done'
        limiter, learner = self.limiter, self.learner
        while not self._stopping.is_set():
            self._drain()
            if self.phase == 'done' or not (self.tracker.refilled() and self.buffer_size):
                self._periodic()
                self._stopping.wait(0.05)
                continue
            if not limiter.await_can_update(0.1):
                self._periodic()
                continue
            self._drain()
            metrics = learner.update()
            limiter.updated()
            self.phase = 'finetune'
            updates = learner.counters['updates']
            if updates % self.settings.metrics_every == 0:
                for name, value in metrics_to_floats(metrics).items():
                    self.writer.add_scalar(f'finetune/{name}', value, updates)
            every = self.settings.checkpoint_every_updates
            if every and updates % every == 0:
                self._checkpoint()
            self.notify()
            self._periodic()

    def _drain(self):
        while self._rows:
            rows = self._rows.popleft()
            online = rows[~flag_set(rows, EVALUATION)]
            chunks = chunk_rows(self.chunks, online)
            if len(chunks):
                self.learner.online_replay.add(chunks.observation, chunks.action, chunks.reward,
                                               chunks.next_observation, chunks.terminal)
            for key, obs, action in self.scores.add_rows(rows):
                self._score(key, obs, action)
        self.buffer_size = len(self.learner.online_replay)
        while self._reports:
            self.scores.add_report(self._reports.popleft())
            correlation = self.scores.correlation()
            if correlation is not None:
                self.writer.add_scalar('online/reward_return_correlation', correlation,
                                       self.limiter.updates)

    @torch.no_grad()
    def _score(self, key, obs, action):
        model = self.learner.nets.reward_model
        if not self.learner.coherent or model is None:
            return
        if self.chunk > 1:  # the episode's chunks as executed from its start, whole ones
            whole = len(obs) // self.chunk
            obs, action = obs[:whole * self.chunk:self.chunk], action[:whole * self.chunk]
            action = action.reshape(whole, -1)
            if not whole:
                return
        device, s = self.learner.device, self.learner.settings
        log_q = model(torch.as_tensor(obs, dtype=torch.float32, device=device)).log_prob(
            torch.as_tensor(action, dtype=torch.float32, device=device))
        reward = losses.coherent_reward(log_q, s.prior_log_prob, s.alpha)
        self.scores.add_score(key, float(reward.sum()))
        self.writer.add_scalar('online/episode_coherent_reward_mean', float(reward.mean()),
                               self.limiter.updates)

    def _periodic(self):
        now, updates = time.monotonic(), self.learner.counters['updates']
        published_at, published_updates = self._published
        new = updates - published_updates
        by_count = self.settings.publish_every_updates and new >= \
            self.settings.publish_every_updates
        by_time = self.settings.publish_every_s and \
            now - published_at >= self.settings.publish_every_s
        if new > 0 and (by_count or by_time):
            self._publish_weights()
        then, before = self._rate
        if now - then >= RATE_WINDOW_S:
            self.updates_per_s = (updates - before) / (now - then)
            self._rate = (now, updates)
            inserts, minimum = self.limiter.inserts, self.limiter.min_inserts
            scalars = {'updates_per_s': self.updates_per_s, 'online_transitions': inserts,
                       'buffer_size': self.buffer_size, 'accept_until':
                       self.limiter.accept_until(), 'weights_version': self.weights_version}
            if inserts >= minimum:
                scalars['achieved_ratio'] = updates / (inserts - minimum + 1)
            for name, value in scalars.items():
                self.writer.add_scalar(f'learner/{name}', value, updates)

    def _publish_weights(self):
        self.weights_version += 1
        data = self.learner.export_policy(self.weights_version)
        # On disk before it goes out: a learner killed at any moment restarts above every
        # version a policy node may hold (published_version), never at one it would refuse.
        replace_file(self.settings.paths['policy'], data)
        self.publish(data)
        self._published = (time.monotonic(), self.learner.counters['updates'])
        self.writer.add_scalar('learner/weights_version', self.weights_version,
                               self.learner.counters['updates'])

    def _checkpoint(self, next_phase='online'):
        counts = self.tracker.snapshot()
        node = {'weights_version': self.weights_version, 'method': self.config.method,
                'obs_dim': self.obs_dim, 'action_dim': self.action_dim, 'chunk': self.chunk,
                'next_phase': next_phase, **counts}
        save_checkpoint(self.settings.paths['checkpoint'],
                        {'learner': self.learner.state_dict(), 'node': node})
