"""
Episodes in a task env: demonstrations from an expert and deterministic evaluation.

act(obs) may return a chunk of H actions (H * d values, core/chunks.py): they are executed
open loop, one per step, and the next call comes after the chunk (a new episode starts a new
chunk). A d-valued action is a chunk of one.
"""

from csil_ros.core.chunks import ActionQueue
from csil_ros.core.data import transitions_from_episodes
import numpy as np
from sim_bridge.tasks import expert_generator


def run_episode(env, act, seed):
    """Roll out one episode with act(obs) -> unit action(s); return the episode dict and stats."""
    obs, _ = env.reset(seed=seed)
    observations, actions, total, info = [obs], [], 0.0, {}
    terminated = truncated = False
    queue = ActionQueue(env.action_space.shape[0])
    while not (terminated or truncated):
        action = queue.pop()
        if action is None:
            action = queue.start(act(obs))
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        total += float(reward)
    episode = {'observations': np.asarray(observations), 'actions': np.asarray(actions),
               'terminal': bool(terminated), 'truncated': bool(truncated)}
    return episode, {'return': total, 'success': bool(info.get('success', False)),
                     'length': len(actions)}


def collect_demonstrations(env, expert, episodes: int, seed: int, task: str):
    """Roll out a scripted or trained expert; return (DemonstrationSet, per-episode stats)."""
    rollouts, stats = [], []
    for index in range(episodes):
        expert.reset(expert_generator(seed + index))
        episode, stat = run_episode(env, expert.act, seed + index)
        rollouts.append(episode)
        stats.append(stat)
    demos = transitions_from_episodes(
        rollouts, metadata={'source': 'expert rollout', 'task': task, 'seed': seed,
                            'episodes': episodes})
    return demos, stats


def evaluate(env, act, episodes: int, seed: int) -> dict:
    """Evaluate a deterministic policy: mean and std of return, success rate where defined."""
    stats = [run_episode(env, act, seed + index)[1] for index in range(episodes)]
    returns = np.array([s['return'] for s in stats])
    return {'return_mean': float(returns.mean()), 'return_std': float(returns.std()),
            'success_rate': float(np.mean([s['success'] for s in stats])),
            'episodes': episodes, 'returns': returns.tolist()}
