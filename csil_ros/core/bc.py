"""Phase 1: behavioural cloning of the demonstrations (csil-implementation.md)."""

from csil_ros.core.config import BCConfig
from csil_ros.core.phases import PhaseInProgress
from csil_ros.core.replay import DemonstrationReplay
import torch
from tqdm import tqdm


def train_bc(policy: torch.nn.Module, demos: DemonstrationReplay, config: BCConfig,
             generator: torch.Generator, phase: PhaseInProgress, progress: bool = True,
             on_metrics=None, log_every: int = 500) -> dict:
    """
    Train policy in place with the phase's optimiser on its BC loss; return the last metrics.

    Runs the phase from phase.done to phase.steps, counting each step in phase.done, so a stop
    raised by on_metrics leaves a phase that a checkpoint can resume.

    The loss is policy.bc_loss: the faithful loss for the Gaussian policies, the likelihood for
    the spline flows (plus config.flow_mode_weight x the squared error of their deterministic
    action), the flow-matching regression for the flow-matching policies.
    on_metrics(step, metrics) is called every log_every steps with float metrics.
    """
    last = {}
    bar = tqdm(range(phase.done, phase.steps), desc='BC pretraining', disable=not progress,
               unit='step', mininterval=1.0, initial=phase.done, total=phase.steps)
    for step in bar:
        batch = demos.sample(config.batch_size, generator)
        loss, metrics = policy.bc_loss(batch.observation, batch.action, config)
        phase.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        phase.optimizer.step()
        phase.done = step + 1
        if step % log_every == 0 or step == phase.steps - 1:
            last = {k: float(v) for k, v in metrics.items()}
            bar.set_postfix({name: f'{value:.4f}' for name, value in last.items()})
            if on_metrics is not None:
                on_metrics(step, last)
    return last
