"""
The learner: networks, optimisers and counters of one run; phases are explicit calls.

    learner = Learner(obs_dim, action_dim, config, demos)   # builds, does not train
    learner.pretrain_policy()                               # Phase 1 (BC), or load_policy()
    learner.start_finetuning()                              # actor, reward model, frozen pi_BC
    learner.pretrain_critic()                               # Phase 2 (SARSA)
    metrics = learner.update()                              # Phase 3, once per env step

With action chunks of H (config.policy.chunk), action_dim is the policy's H * d, and the
demonstrations and online transitions are chunk transitions (core/chunks.py).
"""

import copy
from typing import Optional

from csil_ros.core import bc, updates
from csil_ros.core.chunks import chunk_discount, step_action_dim
from csil_ros.core.config import LearnerConfig, method_uses_coherent_reward
from csil_ros.core.critics import Critic
from csil_ros.core.data import DemonstrationSet
from csil_ros.core.phases import PhaseInProgress
from csil_ros.core.policies import build_policy
from csil_ros.core.replay import DemonstrationReplay, OnlineReplay
from csil_ros.core.runtime import adam, resolve_device, set_torch_threads, variance_dtype
from csil_ros.core.serialization import policy_from_bytes, policy_to_bytes
from csil_ros.core.spaces import (check_refinement_temperature, coherent_alpha,
                                  max_coherent_reward, uniform_prior_log_prob)
import numpy as np
import torch
from tqdm import tqdm


def warmup_learning_rate(learning_rate: float, update: int, warmup_updates: int) -> float:
    """
    Return the learning rate of update number `update` (0 first) under a linear warmup.

    The rate ramps as learning_rate * (update + 1) / warmup_updates up to learning_rate;
    warmup_updates 0 is no warmup (the reference).
    """
    if warmup_updates < 0 or update < 0:
        raise ValueError(f'warmup_updates and update must be >= 0, got {warmup_updates} and '
                         f'{update}')
    if warmup_updates == 0:
        return learning_rate
    return learning_rate * min(1.0, (update + 1) / warmup_updates)


def metrics_to_floats(metrics: dict) -> dict:
    """Convert detached metric tensors to floats (synchronises a GPU, so call it sparingly)."""
    return {k: float(v) for k, v in metrics.items()}


class Learner:
    """CSIL (and its BC, SQIL, SAC relatives) for one observation and action size."""

    def __init__(self, obs_dim: int, action_dim: int, config: LearnerConfig,
                 demos: DemonstrationSet = None):
        self.config, self.obs_dim, self.action_dim = config, obs_dim, action_dim
        set_torch_threads(config.torch_threads)
        self.device = resolve_device(config.device)
        self.coherent = method_uses_coherent_reward(config.method)
        if config.method != 'sac' and demos is None:
            raise ValueError(f'method {config.method!r} needs demonstrations')
        if demos is not None and (demos.obs_dim, demos.action_dim) != (obs_dim, action_dim):
            raise ValueError(f'demonstrations have sizes ({demos.obs_dim}, {demos.action_dim}), '
                             f'the learner ({obs_dim}, {action_dim})')
        # action_dim is the policy's: H * d with action chunks (core/chunks.py), so alpha,
        # the prior and SAC's target entropy are those of the extended action.
        self.chunk = config.policy.chunk
        step_action_dim(action_dim, self.chunk)
        alpha = coherent_alpha(action_dim)
        ft = config.finetune
        if self.coherent:
            check_refinement_temperature(ft.beta, alpha)
        warmup_learning_rate(ft.actor_learning_rate, 0, ft.actor_warmup_updates)
        # One transition is one chunk: the critic bootstraps H steps on. A chunk's coherent
        # reward has a step's bound (alpha = 1 / (H d)).
        gamma = chunk_discount(ft.discount, self.chunk)
        self.settings = updates.UpdateSettings(
            method=config.method, alpha=alpha, prior_log_prob=uniform_prior_log_prob(action_dim),
            beta=ft.beta, gamma=gamma, tau=ft.tau, jacobian_penalty=ft.jacobian_penalty,
            refine_reward=ft.refine_reward, log_ratio_floor=ft.online_log_ratio_floor,
            max_value=max_coherent_reward(config.policy.variance_floor) / (1.0 - gamma),
            target_entropy=-float(action_dim),
            reward_in_q=ft.reward_in_q, reward_grad_clip=ft.reward_grad_clip,
            per_head_bellman=config.critic.per_head_bellman)

        torch.manual_seed(config.seed)  # network initialisation
        self.generator = torch.Generator(device=self.device).manual_seed(config.seed + 1)
        self.index_generator = torch.Generator().manual_seed(config.seed + 2)
        actor = build_policy(obs_dim, action_dim, config.policy).to(self.device)
        if config.policy.kind == 'hetstat':
            actor.variance_dtype = variance_dtype(config.variance_precision, self.device)
        critic = Critic(obs_dim, action_dim, config.critic).to(self.device)
        if demos is not None:
            mean, std = demos.observation_statistics()
            actor.normalizer.set_statistics(mean, std)
            critic.normalizer.set_statistics(mean, std)
        self.nets = updates.Networks(actor=actor, critic=critic,
                                     target_critic=self._frozen_copy(critic))
        if not self.coherent and config.method in ('sqil', 'sac'):
            self.nets.log_temperature = torch.tensor(
                float(np.log(ft.entropy_init)), device=self.device, requires_grad=True)
        self.opts = self._finetune_optimizers()
        self.demo_replay = DemonstrationReplay(demos, self.device) if demos is not None else None
        self.online_replay = OnlineReplay(obs_dim, action_dim, config.replay.online_capacity,
                                          self.device)
        self.counters = {'bc_steps': 0, 'critic_pretrain_steps': 0, 'updates': 0}
        # The pretraining phase that has started and not finished (resumed by a checkpoint).
        self.phase = None

    @staticmethod
    def _frozen_copy(module: torch.nn.Module) -> torch.nn.Module:
        frozen = copy.deepcopy(module)
        for p in frozen.parameters():
            p.requires_grad_(False)
        return frozen

    def _finetune_optimizers(self) -> updates.Optimizers:
        ft = self.config.finetune
        opts = updates.Optimizers(
            actor=adam(self.nets.actor.parameters(), ft.actor_learning_rate),
            critic=adam(self.nets.critic.parameters(), ft.critic_learning_rate))
        if self.nets.reward_model is not None and ft.refine_reward:
            opts.reward = torch.optim.SGD(self.nets.reward_model.parameters(),
                                          lr=ft.reward_learning_rate)
        if self.nets.log_temperature is not None:
            opts.temperature = adam([self.nets.log_temperature], ft.entropy_learning_rate)
        return opts

    @property
    def policy(self) -> torch.nn.Module:
        """Return the actor, the policy that is deployed."""
        return self.nets.actor

    def pretrain_policy(self, steps: int = None, progress: bool = True, on_metrics=None,
                        log_every: int = 500) -> dict:
        """Phase 1: faithful BC of the actor on the demonstrations."""
        phase = self._start_phase('bc', self.config.bc.steps if steps is None else steps)
        metrics = bc.train_bc(self.nets.actor, self.demo_replay, self.config.bc,
                              self.index_generator, phase, progress, on_metrics, log_every)
        self._finish_phase(phase)
        return metrics

    def _phase_optimizer(self, name: str) -> torch.optim.Optimizer:
        if name == 'bc':
            return adam(self.nets.actor.parameters(), self.config.bc.learning_rate)
        return adam(self.nets.critic.parameters(), self.config.critic_pretrain.learning_rate)

    def _start_phase(self, name: str, steps: int) -> PhaseInProgress:
        """
        Return the phase restored from a checkpoint, or start it with a fresh optimiser.

        A restored phase runs to the budget asked now (a restart may change it); one that has
        already taken more steps ends at once with them.
        """
        if self.phase is None:
            self.phase = PhaseInProgress(name, steps, self._phase_optimizer(name))
        elif self.phase.name != name:
            raise RuntimeError(f'{self.phase.name} is in progress ({self.phase.done} of '
                               f'{self.phase.steps} steps): finish it before {name}')
        self.phase.steps = max(steps, self.phase.done)
        self.phase.restore_torch_rng()
        return self.phase

    def _finish_phase(self, phase: PhaseInProgress) -> None:
        self.counters[f'{phase.name}_steps'] += phase.done
        self.phase = None

    def load_policy(self, data: bytes) -> Optional[PhaseInProgress]:
        """
        Use a pretrained policy (serialised bytes) as the actor instead of Phase 1.

        A BC phase in progress (restored from a checkpoint of a run stopped in BC) is dropped
        and returned, for the caller to report: the given policy replaces BC, so critic
        pretraining can start after it. Returns None where there was none.
        """
        expected = {'obs_dim': self.obs_dim, 'action_dim': self.action_dim,
                    'policy': self.config.policy.to_dict()}
        policy, _ = policy_from_bytes(data, expected_architecture=expected)
        self.nets.actor.load_state_dict(policy.state_dict())
        dropped = self.phase if self.phase is not None and self.phase.name == 'bc' else None
        if dropped is not None:
            self.phase = None
        return dropped

    def start_finetuning(self) -> None:
        """Copy the BC actor into the reward model and the frozen reference pi_BC."""
        if self.coherent:
            self.nets.reward_model = copy.deepcopy(self.nets.actor)
            self.nets.reference = self._frozen_copy(self.nets.actor)
        self.opts = self._finetune_optimizers()

    def pretrain_critic(self, steps: int = None, progress: bool = True, on_metrics=None,
                        log_every: int = 500) -> dict:
        """Phase 2: SARSA critic pretraining on demonstrations (coherent methods only)."""
        if self.nets.reference is None:
            raise RuntimeError('call start_finetuning() before pretrain_critic()')
        cfg = self.config.critic_pretrain
        phase = self._start_phase('critic_pretrain', cfg.steps if steps is None else steps)
        last = {}
        bar = tqdm(range(phase.done, phase.steps), desc='critic pretraining', unit='step',
                   disable=not progress, mininterval=1.0, initial=phase.done, total=phase.steps)
        for step in bar:
            batch = self.demo_replay.sample(cfg.batch_size, self.index_generator)
            metrics = updates.critic_pretrain_step(self.nets, phase.optimizer, batch,
                                                   self.settings, self.generator)
            phase.done = step + 1
            if step % log_every == 0 or step == phase.steps - 1:
                last = metrics_to_floats(metrics)
                bar.set_postfix(bellman=f'{last["sq_bellman_error"]:.4f}')
                if on_metrics is not None:
                    on_metrics(step, last)
        self._finish_phase(phase)
        return last

    def ready_to_update(self) -> bool:
        """Return whether the online buffer holds enough transitions to start Phase 3."""
        return len(self.online_replay) >= max(1, self.config.replay.min_online_transitions)

    def update(self) -> dict:
        """Phase 3: one update on a fresh mixed minibatch; returns detached metrics."""
        if self.config.method == 'bc':
            raise RuntimeError('method bc does not finetune')
        if self.coherent and self.nets.reference is None:
            raise RuntimeError('call start_finetuning() before update()')
        rc = self.config.replay
        online = self.online_replay.sample(rc.online_batch_size, self.index_generator)
        demo = None
        if self.demo_replay is not None and self.config.method != 'sac':
            demo = self.demo_replay.sample(rc.demo_batch_size, self.index_generator)
        ft = self.config.finetune
        # From the update count, so a resumed learner continues the ramp where it stopped.
        actor_rate = warmup_learning_rate(ft.actor_learning_rate, self.counters['updates'],
                                          ft.actor_warmup_updates)
        for group in self.opts.actor.param_groups:
            group['lr'] = actor_rate
        metrics = updates.finetune_step(self.nets, self.opts, demo, online, self.settings,
                                        self.generator)
        self.counters['updates'] += 1
        if not torch.isfinite(metrics['critic_loss'] + metrics['actor_loss']):
            raise FloatingPointError(
                f'update {self.counters["updates"]} diverged (non-finite loss): '
                f'{metrics_to_floats(metrics)}')
        return metrics

    @torch.no_grad()
    def act(self, observation, deterministic: bool = False) -> np.ndarray:
        """Return an action in [-1, 1] for one observation (or a batch)."""
        obs = torch.as_tensor(np.asarray(observation, dtype=np.float32), device=self.device)
        dist = self.nets.actor(obs)
        action = dist.mode() if deterministic else dist.rsample(self.generator)
        return action.cpu().numpy()

    def export_policy(self, version: int) -> bytes:
        """Serialise the actor with a version and the update count as its step."""
        return policy_to_bytes(self.nets.actor, version, self.counters['updates'])

    def state_dict(self, include_replay: bool = False) -> dict:
        """Return everything needed to resume: networks, optimisers, counters, RNG states."""
        nets = {name: getattr(self.nets, name).state_dict()
                for name in ('actor', 'critic', 'target_critic', 'reward_model', 'reference')
                if getattr(self.nets, name) is not None}
        opts = {name: getattr(self.opts, name).state_dict()
                for name in ('actor', 'critic', 'reward', 'temperature')
                if getattr(self.opts, name) is not None}
        state = {'networks': nets, 'optimizers': opts, 'counters': dict(self.counters),
                 'generator': self.generator.get_state(),
                 'index_generator': self.index_generator.get_state()}
        if self.nets.log_temperature is not None:
            state['log_temperature'] = self.nets.log_temperature.detach().clone()
        if self.phase is not None:
            state['phase'] = self.phase.state_dict()
        if include_replay:
            state['online_replay'] = self.online_replay.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a state written by state_dict (same config and sizes)."""
        nets = state['networks']
        if 'reference' in nets and self.nets.reference is None:
            self.start_finetuning()
        for name, values in nets.items():
            getattr(self.nets, name).load_state_dict(values)
        if 'log_temperature' in state:
            with torch.no_grad():
                self.nets.log_temperature.copy_(state['log_temperature'])
        self.opts = self._finetune_optimizers()
        for name, values in state['optimizers'].items():
            getattr(self.opts, name).load_state_dict(values)
        self.counters = dict(state['counters'])
        self.generator.set_state(state['generator'])
        self.index_generator.set_state(state['index_generator'])
        self.phase = None  # a checkpoint from between phases, or from before phases were kept
        if 'phase' in state:
            self.phase = PhaseInProgress.from_state_dict(
                state['phase'], self._phase_optimizer(state['phase']['name']))
        if 'online_replay' in state:
            self.online_replay.load_state_dict(state['online_replay'])
