"""
Task registry: MuJoCo environments with physical action bounds and ROS-publishable state.

Nothing in this package imports ROS; a test enforces it. ``make_task(name, seed)`` returns a
gymnasium.Env whose actions are in [-1, 1] and which exposes ``action_bounds``,
``joint_names``, ``max_episode_steps``, ``control_rate_hz`` and ``robot_state()``.
"""

from pathlib import Path

import numpy as np
from sim_bridge.tasks import push, reach
from sim_bridge.tasks.locomotion import GYM_IDS, LocomotionTask
from sim_bridge.tasks.push import PushTask
from sim_bridge.tasks.push_expert import EXPERT_STYLES, PushExpert
from sim_bridge.tasks.reach import ReachMidTask, ReachNarrowTask, ReachTask
from sim_bridge.tasks.reach_expert import ReachExpert

DEFAULT_TASK = 'reach'  # README, "`reach`": the one arm task whose BC CSIL lifts from its bag
EXPERT_DIR = Path(__file__).resolve().parents[1] / 'experts'  # trained SAC expert weights
TASK_NAMES = ('push', 'reach', 'reach_narrow', 'reach_mid') + tuple(GYM_IDS)
# Scored by success rate; the others by normalised return.
SUCCESS_TASKS = ('push', 'reach', 'reach_narrow', 'reach_mid')
# One arm, one expert.
REACH_TASKS = {'reach': ReachTask, 'reach_narrow': ReachNarrowTask, 'reach_mid': ReachMidTask}


def make_task(name: str, seed: int | None = None):
    """
    Build the task env ``name``; with ``seed``, seed its generator and its action space.

    Raises ValueError for an unknown name, listing the known ones.
    """
    if name == 'push':
        env = PushTask()
    elif name in REACH_TASKS:
        env = REACH_TASKS[name]()
    elif name in GYM_IDS:
        env = LocomotionTask(name)
    else:
        raise ValueError(f'unknown task {name!r}; known tasks: {", ".join(TASK_NAMES)}')
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def check_expert_style(name: str, style: str) -> str:
    """
    Return ``style`` if task ``name``'s expert has it, else raise ValueError saying why.

    Push's demonstrator has the styles of push_expert.EXPERT_STYLES; a trained locomotion
    expert is one policy, so only the default 'teleoperator' (the bundled bags') names it.
    """
    if style not in EXPERT_STYLES:
        raise ValueError(f'unknown expert style {style!r}; known: {", ".join(EXPERT_STYLES)}')
    if name != 'push' and style != 'teleoperator':
        raise ValueError(f"expert style {style!r} is push's; the {name} expert is a trained "
                         f'policy with none')
    return style


def expert_generator(seed: int) -> np.random.Generator:
    """
    Return the expert's random stream for ``seed``, independent of the task's.

    ``reset(seed=seed)`` seeds the task with the stream np.random.default_rng(seed) draws from,
    so an expert reset with that would take its per-episode speed and posture from the same
    numbers as the start joint angles. Demonstrations made that way gave reach_mid's BC a
    median of 0.39 over 6 sets of 10, against 0.78 over 7 sets with this stream (README,
    "`reach_mid`").
    """
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])


def make_expert(name: str, env, style: str = 'teleoperator'):
    """
    Return the task's expert (reset(rng), act(obs) -> [-1, 1]^d) for demonstrations.

    ``style`` picks push's demonstrator (push_expert.EXPERT_STYLES); the trained locomotion
    experts have one. Raises ValueError where no expert exists, saying what to pass instead.
    """
    check_expert_style(name, style)
    if name == 'push':
        return PushExpert(env.unwrapped, **EXPERT_STYLES[style])
    if name in REACH_TASKS:
        return ReachExpert(env.unwrapped)
    weights = EXPERT_DIR / f'{name}.safetensors'
    if name in GYM_IDS and weights.is_file():
        # Imported here: torch is 3.6 of the bridge node's 4.9 s of imports, and the bridge
        # never makes an expert (a SIGINT in a start that long was lost: nodes/startup.py).
        from sim_bridge.tasks.policy_expert import PolicyExpert
        return PolicyExpert(weights.read_bytes())
    raise ValueError(f'no expert for task {name!r} yet (no {weights}): train one with '
                     f'`csil-ros train-expert --task {name}`, or pass a demonstration set '
                     f'(csil-ros import-demos)')


def episode_outcome(name: str, episode: dict) -> str:
    """
    Return how an episode of task ``name`` ended: its failure mode, or 'success'.

    ``episode`` has 'observations' (the reset one first) and 'terminal'
    (reference/rollouts.run_episode). Push and the reach tasks: their module's
    ``episode_outcome``; the locomotion tasks end early only when the robot falls (or leaves
    its healthy range): 'fell', else 'time limit'.
    """
    if name == 'push':
        return push.episode_outcome(episode['observations'])
    if name in REACH_TASKS:
        return reach.episode_outcome(episode['observations'], REACH_TASKS[name].success_radius)
    if name in GYM_IDS:
        return 'fell' if episode['terminal'] else 'time limit'
    raise ValueError(f'unknown task {name!r}; known tasks: {", ".join(TASK_NAMES)}')


def episode_parameters(name: str, observation):
    """
    Return what sets an episode of task ``name`` apart, read from its reset observation.

    Push: the goal's offset from the puck (m); the reach tasks: the target (m). The locomotion
    tasks start from one pose plus small noise and return None. ``bench paired-eval`` splits
    episodes by how far these are from the nearest demonstration's.
    """
    observation = np.asarray(observation, dtype=np.float64)
    if name == 'push':
        return observation[push.OBS_GOAL_FROM_PUCK]
    if name in REACH_TASKS:
        return observation[reach.OBS_TARGET]
    if name in GYM_IDS:
        return None
    raise ValueError(f'unknown task {name!r}; known tasks: {", ".join(TASK_NAMES)}')
