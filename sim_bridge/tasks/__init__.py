"""
Task registry: MuJoCo environments with physical action bounds and ROS-publishable state.

Nothing in this package imports ROS; a test enforces it. ``make_task(name, seed)`` returns a
gymnasium.Env whose actions are in [-1, 1] and which exposes ``action_bounds``,
``joint_names``, ``max_episode_steps``, ``control_rate_hz`` and ``robot_state()``.
"""

from sim_bridge.tasks.locomotion import GYM_IDS, LocomotionTask
from sim_bridge.tasks.push import PushTask

DEFAULT_TASK = 'push'
TASK_NAMES = ('push',) + tuple(GYM_IDS)


def make_task(name: str, seed: int | None = None):
    """
    Build the task env ``name``; with ``seed``, seed its generator and its action space.

    Raises ValueError for an unknown name, listing the known ones.
    """
    if name == 'push':
        env = PushTask()
    elif name in GYM_IDS:
        env = LocomotionTask(name)
    else:
        raise ValueError(f'unknown task {name!r}; known tasks: {", ".join(TASK_NAMES)}')
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env
