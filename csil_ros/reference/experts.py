"""Experts that produce demonstrations for the reference loop, by task name."""

from sim_bridge.tasks.push_expert import PushExpert


def make_expert(task: str, env):
    """Return an expert with reset(rng) and act(obs) for task, or raise naming what exists."""
    if task == 'push':
        return PushExpert(env.unwrapped)
    raise ValueError(f'no built-in expert for task {task!r} yet: pass --demos with a '
                     f'demonstration set (csil-ros import-demos) instead')
