"""
CSIL's losses as pure functions of tensors: each returns (loss, metrics).

Names follow csil-implementation.md and the seed paper; metrics are detached scalar tensors, so a
caller decides when to synchronise and log.
"""

from csil_ros.core.distributions import TanhGaussian
import torch


def _metrics(**values):
    return {name: value.detach() for name, value in values.items()}


def faithful_bc_loss(loc: torch.Tensor, cut_dist: TanhGaussian, action: torch.Tensor):
    """
    Phase 1: mean((tanh(loc) - a)^2) + mean(-log q_cut(a|s)).

    The squared error trains the mean path, the likelihood of the cut distribution (stop-gradient
    mean and features) only the variance (csil-implementation.md, Phase 1).
    """
    squared_error = (torch.tanh(loc) - action).square().mean()
    nll = -cut_dist.log_prob(action).mean()
    return squared_error + nll, _metrics(bc_mse=squared_error, bc_nll=nll)


def coherent_reward(log_q: torch.Tensor, prior_log_prob: float, alpha: float) -> torch.Tensor:
    """Return r(s, a) = alpha (log q(a|s) - log p(a)) (seed Eq. 2 and Definition 1)."""
    return alpha * (log_q - prior_log_prob)


def action_jacobian_penalty(q: torch.Tensor, action: torch.Tensor,
                            rows: int = None) -> torch.Tensor:
    """
    Return sqrt(mean_b ||dQ(s_b, a_b)/da_b||^2); needs action.requires_grad and q from it.

    Q is evaluated per sample, so the gradient of sum(Q) is the per-sample Jacobian; the graph is
    kept so that the penalty itself can be differentiated (sil/config.py, grad_norm_sf). When q
    covers only the first `rows` rows of action (the demonstrations of a mixed batch), the mean
    runs over those rows: the others have zero gradient and would shrink the penalty.
    """
    (grad,) = torch.autograd.grad(q.sum(), action, create_graph=True)
    if rows is not None:
        grad = grad[:rows]
    return torch.sqrt(grad.square().sum(-1).mean())


def soft_bellman_loss(q: torch.Tensor, reward: torch.Tensor, discount: torch.Tensor,
                      gamma: float, next_value: torch.Tensor):
    """
    Return mean((Q(s, a) - (r + gamma * notdone * V(s')))^2) with a fixed target.

    q is (batch,) or (heads, batch): every head regressed to the same target, averaged.
    """
    target = (reward + gamma * discount * next_value).detach()
    error = q - target
    sq = error.square().mean()
    return sq, _metrics(sq_bellman_error=sq, q_mean=q.mean(), target_mean=target.mean())


def reward_refinement_loss(demo_reward: torch.Tensor, online_reward: torch.Tensor,
                           log_ratio_floor: float):
    """
    Return -mean_demo r + mean_online [exp(-max(r, floor)) - 1 + r].

    Raising the demonstrations' reward keeps the BC likelihood; the second term is an
    f-divergence (KL) estimator that can never be negative and pulls the online reward down
    (sil/config.py CoherentConfig, http://joschu.net/blog/kl-approx.html). The floor keeps rare
    very negative online rewards from dominating. Deviation: the reference clips only inside
    exp and adds the unclipped r, so below the floor the gradient (+1) pushes such rewards
    further down without bound (we saw the MLP ablation's reward diverge to -1e21 within five
    updates); here r is clipped in both places, so those outliers carry no gradient, which is
    what the reference's comment says it intends.
    """
    demo_mean = demo_reward.mean()
    safe = torch.clamp(online_reward, min=log_ratio_floor)
    kl_estimate = (torch.exp(-safe) - 1.0 + safe).mean()
    return -demo_mean + kl_estimate, _metrics(
        expert_reward=demo_mean, online_reward=online_reward.mean(), kl_estimate=kl_estimate)


def actor_loss(q_pi: torch.Tensor, log_pi: torch.Tensor, log_prior: torch.Tensor,
               temperature):
    """
    Return mean(temperature (log pi(a|s) - log prior(a|s)) - Q(s, a)), a ~ pi (seed Eq. 3).

    CSIL's prior is the frozen BC policy with temperature beta; SAC and SQIL use the entropy
    (log prior = 0) with a tuned temperature.
    """
    kl = (log_pi - log_prior).mean()
    loss = temperature * kl - q_pi.mean()
    return loss, _metrics(actor_kl=kl, actor_q=q_pi.mean(), actor_log_prob=log_pi.mean())


def temperature_loss(log_temperature: torch.Tensor, log_pi: torch.Tensor,
                     target_entropy: float):
    """Return SAC's temperature loss -log_alpha * (log pi + target_entropy)."""
    loss = -(log_temperature * (log_pi.detach() + target_entropy)).mean()
    return loss, _metrics(temperature=log_temperature.exp())
