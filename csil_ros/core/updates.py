"""
The update steps of Phases 2 and 3, reading top to bottom like the paper (CleanRL style).

Each step takes the networks, their optimisers, minibatches and a generator, changes the
parameters and returns detached metrics; nothing here logs.
"""

from dataclasses import dataclass

from csil_ros.core import losses
from csil_ros.core.config import method_uses_coherent_reward
from csil_ros.core.replay import Batch
import torch
from torch import nn
from torch.func import functional_call


@dataclass
class Networks:
    """The networks of one learner (reward_model and reference exist after Phase 1)."""

    actor: nn.Module  # the policy being finetuned (starts as the BC policy)
    critic: nn.Module
    target_critic: nn.Module  # Polyak average of critic
    reward_model: nn.Module = None  # CSIL: copy of BC, refined online
    reference: nn.Module = None  # CSIL: frozen copy of BC, the KL anchor pi_BC
    log_temperature: torch.Tensor = None  # SAC / SQIL: tuned entropy temperature


@dataclass
class Optimizers:
    """One optimiser per parameter group."""

    actor: torch.optim.Optimizer
    critic: torch.optim.Optimizer
    reward: torch.optim.Optimizer = None
    temperature: torch.optim.Optimizer = None


@dataclass
class UpdateSettings:
    """Constants of an update, derived once from the config by the learner."""

    method: str  # 'csil', 'csil_mlp', 'csil_no_refine', 'sqil' or 'sac'
    alpha: float  # coherent reward temperature 1/d
    prior_log_prob: float  # uniform prior on [-1, 1]^d
    beta: float  # KL-to-BC weight (CSIL)
    gamma: float
    tau: float
    jacobian_penalty: float
    refine_reward: bool
    log_ratio_floor: float
    max_value: float  # CSIL bound on V(s'): spaces.max_coherent_reward / (1 - gamma)
    target_entropy: float  # SAC / SQIL: -d
    # CSIL option: the critic learns only the continuation C(s, a) = gamma E[V(s')] and
    # Q = r(s, a) + C(s, a) adds the reward model's known reward (FinetuneConfig.reward_in_q).
    reward_in_q: bool = False
    reward_grad_clip: float = 0.0  # FinetuneConfig.reward_grad_clip; 0: none (reference)
    per_head_bellman: bool = False  # CriticConfig.per_head_bellman; False: the min (reference)


def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Move target parameters a fraction tau towards source (in place, fused)."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def _coherent_reward(model: nn.Module, obs, action, s: UpdateSettings) -> torch.Tensor:
    return losses.coherent_reward(model(obs).log_prob(action), s.prior_log_prob, s.alpha)


def _frozen_call(module: nn.Module, *args) -> torch.Tensor:
    """Call module with detached parameters: gradients reach only the inputs."""
    frozen = {k: v.detach() for k, v in module.named_parameters()}
    frozen.update(dict(module.named_buffers()))
    return functional_call(module, frozen, args)


def critic_pretrain_step(nets: Networks, critic_opt: torch.optim.Optimizer, demo: Batch,
                         s: UpdateSettings, generator: torch.Generator) -> dict:
    """Phase 2: one SARSA step on demonstrations with the fixed coherent reward of pi_BC."""
    with torch.no_grad():
        reward = _coherent_reward(nets.reference, demo.observation, demo.action, s)
        # The demonstrator's a'; at an episode's last step there is none (the reference code
        # takes the next episode's first action, a bug), so pi_BC proposes it.
        proposed = nets.reference(demo.next_observation).rsample(generator)
        valid = demo.next_action_valid.unsqueeze(-1)
        next_action = torch.where(valid, demo.next_action, proposed)
        next_value = nets.target_critic(demo.next_observation, next_action)
        target_reward = reward
        if s.reward_in_q:
            # The critic is the continuation C: V(s') = r(s', a') + C(s', a'), no reward now.
            next_value = next_value + _coherent_reward(
                nets.reference, demo.next_observation, next_action, s)
            target_reward = torch.zeros_like(reward)
        next_value = next_value.clamp(max=s.max_value)
    action = demo.action.detach().requires_grad_(True)
    q = nets.critic(demo.observation, action)
    loss, metrics = losses.soft_bellman_loss(
        q, target_reward, demo.discount, s.gamma, next_value)
    jacobian = losses.action_jacobian_penalty(q, action)
    loss = loss + s.jacobian_penalty * jacobian
    critic_opt.zero_grad(set_to_none=True)
    loss.backward()
    critic_opt.step()
    polyak_update(nets.target_critic, nets.critic, s.tau)
    metrics.update(critic_action_grad_norm=jacobian.detach(), reward_mean=reward.mean())
    return metrics


def finetune_step(nets: Networks, opts: Optimizers, demo: Batch, online: Batch,
                  s: UpdateSettings, generator: torch.Generator) -> dict:
    """
    Phase 3: one soft actor-critic update on demo + online transitions.

    All gradients come from the networks as they are at the start of the step (as the
    reference's JAX update does), so one backward pass serves actor, critic, reward model and
    temperature.
    """
    coherent = method_uses_coherent_reward(s.method)
    n_demo = len(demo) if demo is not None else 0
    parts = [b for b in (demo, online) if b is not None]
    obs = torch.cat([b.observation for b in parts])
    action = torch.cat([b.action for b in parts])
    next_obs = torch.cat([b.next_observation for b in parts])
    discount = torch.cat([b.discount for b in parts])
    n = obs.shape[0]

    # Actions from the current policy: at s with gradients (actor loss), at s' without (target).
    dist = nets.actor(obs)
    a_pi = dist.rsample(generator)
    log_pi = dist.log_prob(a_pi)
    with torch.no_grad():
        next_dist = nets.actor(next_obs)
        next_a = next_dist.rsample(generator)
        next_log_pi = next_dist.log_prob(next_a)
    if coherent:
        # pi_BC is frozen: its parameters need no graph, only log q(a_pi) differentiates
        # through a_pi. One pass over [s; s'] serves both (split by rows, whatever the class).
        with torch.no_grad():
            ref = nets.reference(torch.cat((obs, next_obs)))
        ref_now, ref_next = ref[:n], ref[n:]
        log_prior = ref_now.log_prob(a_pi)
        next_log_prior = ref_next.log_prob(next_a)
        temperature = s.beta
    else:
        log_prior = torch.zeros_like(log_pi)
        next_log_prior = torch.zeros_like(next_log_pi)
        temperature = nets.log_temperature.exp().detach()

    # Reward: coherent log-ratio of the reward model, SQIL's 1/0, or the environment's.
    if coherent:
        with torch.set_grad_enabled(s.refine_reward):
            reward = _coherent_reward(nets.reward_model, obs, action, s)
    elif s.method == 'sqil':
        reward = torch.cat((torch.ones(n_demo), torch.zeros(n - n_demo))).to(obs)
    else:
        reward = online.reward

    # Soft value of s' under the current policy, regularised towards the prior.
    decomposed = coherent and s.reward_in_q
    with torch.no_grad():
        next_kl = next_log_pi - next_log_prior
        next_value = nets.target_critic(next_obs, next_a) - temperature * next_kl
        if decomposed:
            next_value = next_value + _coherent_reward(nets.reward_model, next_obs, next_a, s)
        if coherent:
            next_value = next_value.clamp(max=s.max_value)

    # Critic (and reward) loss.
    action = action.detach().requires_grad_(True)
    q_heads = nets.critic.all_heads(obs, action)
    q = q_heads.min(0).values
    critic_loss, metrics = losses.soft_bellman_loss(
        q_heads if s.per_head_bellman else q,
        torch.zeros_like(reward) if decomposed else reward.detach(), discount, s.gamma,
        next_value)
    if coherent and s.refine_reward:
        refine, refine_metrics = losses.reward_refinement_loss(
            reward[:n_demo], reward[n_demo:], s.log_ratio_floor)
        critic_loss = critic_loss + refine
        metrics.update(refine_metrics)
    if coherent and n_demo:
        jacobian = losses.action_jacobian_penalty(q[:n_demo], action, n_demo)
        critic_loss = critic_loss + s.jacobian_penalty * jacobian
        metrics['critic_action_grad_norm'] = jacobian.detach()

    # Actor loss through detached copies of the critic (and reward model): its gradient
    # reaches only the actor.
    q_pi = _frozen_call(nets.critic, obs, a_pi)
    if decomposed:
        q_pi = q_pi + losses.coherent_reward(
            _frozen_call(nets.reward_model, obs).log_prob(a_pi), s.prior_log_prob, s.alpha)
    policy_loss, actor_metrics = losses.actor_loss(q_pi, log_pi, log_prior, temperature)
    metrics.update(actor_metrics)
    total = critic_loss + policy_loss
    if not coherent:
        temp_loss, temp_metrics = losses.temperature_loss(
            nets.log_temperature, log_pi, s.target_entropy)
        total = total + temp_loss
        metrics.update(temp_metrics)

    active = [o for o in (opts.actor, opts.critic, opts.reward, opts.temperature) if o]
    for opt in active:
        opt.zero_grad(set_to_none=True)
    total.backward()
    if coherent and s.refine_reward and s.reward_grad_clip > 0:
        metrics['reward_grad_norm'] = nn.utils.clip_grad_norm_(
            nets.reward_model.parameters(), s.reward_grad_clip).detach()
    for opt in active:
        opt.step()
    polyak_update(nets.target_critic, nets.critic, s.tau)
    metrics.update(reward_mean=reward.mean().detach(), critic_loss=critic_loss.detach(),
                   actor_loss=policy_loss.detach())
    return metrics
