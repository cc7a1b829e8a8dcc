"""
Flow-matching policies (seed Section 3, Appendix B.2): an ODE in the pre-tanh action space.

z_0 ~ N(0, prior_variance I), dz/dt = v(s, z, t) for t from 0 to 1, a = tanh(z_1). With v = 0 the
policy is the tanh-Gaussian prior of HetStat, so a velocity network that is zero at
initialisation and away from the data (a zero-initialised linear map of stationary features)
makes the policy stationary, the flow-matching analogue of the seed's zero noise predictor.

The log-likelihood is the continuous change of variables (Chen et al. 2018; Lipman et al. 2023):
log q(a|s) = log N(z_0) - int_0^1 div v dt - log(1 - a^2), integrated backwards from
z_1 = atanh(a) with explicit Euler steps. The divergence is exact: one vector-Jacobian product
per action dimension (cheap for the small action sizes of robot arms; a Hutchinson estimate
would replace it for large ones). Samples are reparameterised through the same Euler steps, and
their log-prob comes from the forward integration. Both are discretisations of one ODE, so the
log-prob of a sample by inversion differs from the forward one by O(1 / steps).
"""

import math

import torch

LOG_PROB_THRESHOLD = 0.999  # actions are clipped here before atanh, as for the tanh-Gaussian
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _log_one_minus_tanh_sq(z: torch.Tensor) -> torch.Tensor:
    return 2.0 * (math.log(2.0) - z - torch.nn.functional.softplus(-2.0 * z))


class FlowMatchingDistribution:
    """
    The action distribution of a flow-matching policy at a batch of states.

    velocity(context, z, t) -> dz/dt, with context the state part of the velocity network
    computed once per state; trainable says whether the network's parameters need gradients
    (the frozen reference's do not, which saves the double-backward graph).
    """

    def __init__(self, velocity, context: torch.Tensor, action_dim: int, steps: int,
                 prior_std: float, trainable: bool):
        self.velocity, self.context = velocity, context
        self.action_dim, self.steps, self.prior_std = action_dim, steps, prior_std
        self.trainable = trainable
        self._last_sample = None  # (sample, log-prob or None, z_0) of the last rsample

    def __getitem__(self, index) -> 'FlowMatchingDistribution':
        """Return the distribution of the indexed batch rows."""
        return FlowMatchingDistribution(self.velocity, self.context[index], self.action_dim,
                                        self.steps, self.prior_std, self.trainable)

    def _time(self, z: torch.Tensor, t: float) -> torch.Tensor:
        return torch.full_like(z[..., :1], t)

    def _velocity_and_divergence(self, z: torch.Tensor, t: float, graph: bool):
        """Return v(s, z, t) and its exact divergence in z, differentiable when graph."""
        with torch.enable_grad():
            if not z.requires_grad:
                z = z.detach().requires_grad_(True)
            v = self.velocity(self.context, z, self._time(z, t))
            divergence = torch.zeros_like(v[..., 0])
            for i in range(self.action_dim):
                (grad,) = torch.autograd.grad(v[..., i].sum(), z, create_graph=graph,
                                              retain_graph=True)
                divergence = divergence + grad[..., i]
        if not graph:
            return v.detach(), divergence.detach()
        return v, divergence

    def _needs_graph(self, z: torch.Tensor) -> bool:
        return torch.is_grad_enabled() and (
            self.trainable or z.requires_grad or self.context.requires_grad)

    def _base_log_prob(self, z0: torch.Tensor) -> torch.Tensor:
        std = self.prior_std
        return (-0.5 * (z0 / std).square() - math.log(std) - _LOG_SQRT_2PI).sum(-1)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """Return log q(a|s) by integrating z and the divergence from t = 1 back to 0."""
        if self._last_sample is not None and action is self._last_sample[0]:
            sample, log_prob, z0 = self._last_sample
            if log_prob is None:
                log_prob = self._integrate(z0, with_log_prob=True)[1]
                self._last_sample = (sample, log_prob, z0)
            return log_prob
        t = LOG_PROB_THRESHOLD
        z = torch.atanh(action.clamp(-t, t))
        graph = self._needs_graph(z)
        squash = _log_one_minus_tanh_sq(z).sum(-1)
        dt = 1.0 / self.steps
        integral = torch.zeros_like(squash)
        for k in range(self.steps, 0, -1):
            v, divergence = self._velocity_and_divergence(z, k * dt, graph)
            z = z - dt * v
            integral = integral + dt * divergence
        return self._base_log_prob(z) - integral - squash

    def _integrate(self, z: torch.Tensor, with_log_prob: bool):
        dt = 1.0 / self.steps
        log_prob = self._base_log_prob(z) if with_log_prob else None
        graph = self._needs_graph(z)
        for k in range(self.steps):
            if with_log_prob:
                v, divergence = self._velocity_and_divergence(z, k * dt, graph)
                log_prob = log_prob - dt * divergence
            else:
                v = self.velocity(self.context, z, self._time(z, k * dt))
            z = z + dt * v
        action = torch.tanh(z)
        if with_log_prob:
            log_prob = log_prob - _log_one_minus_tanh_sq(z).sum(-1)
        return action, log_prob

    def rsample(self, generator: torch.Generator = None) -> torch.Tensor:
        """
        Draw a reparameterised sample tanh(z_1), z_0 = prior_std * eps.

        With gradients on (the actor update) the divergence is integrated alongside, for the
        log-prob the update asks for next; without (acting, target values) only the sample,
        and a later log_prob of it integrates the same path again from z_0.
        """
        shape = (*self.context.shape[:-1], self.action_dim)
        eps = torch.randn(shape, generator=generator, device=self.context.device,
                          dtype=self.context.dtype)
        z0 = self.prior_std * eps
        action, log_prob = self._integrate(z0, with_log_prob=torch.is_grad_enabled())
        self._last_sample = (action, log_prob, z0)
        return action

    def mode(self) -> torch.Tensor:
        """Return the deterministic action: the ODE image of z_0 = 0 (the prior's mode)."""
        shape = (*self.context.shape[:-1], self.action_dim)
        z0 = torch.zeros(shape, device=self.context.device, dtype=self.context.dtype)
        return self._integrate(z0, with_log_prob=False)[0]

    def entropy_estimate(self, generator: torch.Generator = None) -> torch.Tensor:
        """Return a one-sample entropy estimate -log q(a), a ~ q."""
        return -self.log_prob(self.rsample(generator))


def flow_matching_loss(velocity, context: torch.Tensor, action: torch.Tensor,
                       prior_std: float):
    """
    Return the conditional flow-matching BC loss and its metrics.

    Straight paths z_t = (1 - t) z_0 + t z_1 from a prior draw z_0 to the demonstrated
    z_1 = atanh(a), regressing v(s, z_t, t) on z_1 - z_0 (Lipman et al. 2023, sigma_min = 0).
    This is not the likelihood; it trains the velocity whose ODE the likelihood integrates.
    """
    t = LOG_PROB_THRESHOLD
    z1 = torch.atanh(action.clamp(-t, t))
    z0 = prior_std * torch.randn_like(z1)
    time = torch.rand_like(z1[..., :1])
    zt = (1.0 - time) * z0 + time * z1
    error = velocity(context, zt, time) - (z1 - z0)
    loss = error.square().sum(-1).mean()
    return loss, {'bc_flow_matching': loss.detach()}
