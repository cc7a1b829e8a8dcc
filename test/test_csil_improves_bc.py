"""
A short learning test: CSIL's online phase lifts a deliberately weak BC policy.

Task: a 2-D point mass must reach the origin from a random point on the unit circle and stay
there (25 steps). Three noisy demonstrations and 400 BC steps give a policy that drifts off for
most start angles; CSIL's coherent reward, which is positive where the demonstrations went
(all of them end at the origin), pulls it back. Kept under a minute with small networks.
"""

from csil_ros.core.config import (BCConfig, CriticConfig, CriticPretrainConfig, LearnerConfig,
                                  PolicyConfig, ReplayConfig)
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.learning import Learner
import numpy as np
import torch

STEPS = 25


class PointGoal:
    """Point mass p' = p + 0.1 a, a in [-1, 1]^2, starting on the unit circle."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def reset(self):
        angle = self.rng.uniform(0.0, 2.0 * np.pi)
        self.position, self.t = np.array([np.cos(angle), np.sin(angle)]), 0
        return self.position.astype(np.float32)

    def step(self, action):
        self.position = self.position + 0.1 * np.clip(action, -1.0, 1.0)
        self.t += 1
        return self.position.astype(np.float32), self.t >= STEPS


def _expert(position, rng):
    distance = max(np.linalg.norm(position), 1e-6)
    action = -0.95 * position / distance * min(1.0, distance / 0.1)
    return np.clip(action + 0.05 * rng.normal(size=2), -1.0, 1.0)


def _demos():
    env, rng = PointGoal(0), np.random.default_rng(0)
    episodes = []
    for _ in range(3):
        obs, actions, done = [env.reset()], [], False
        while not done:
            actions.append(_expert(obs[-1], rng))
            position, done = env.step(actions[-1])
            obs.append(position)
        episodes.append({'observations': obs, 'actions': actions, 'terminal': False})
    return transitions_from_episodes(episodes)


def _evaluate(learner, episodes=30):
    env, successes, distances = PointGoal(123), 0, []
    for _ in range(episodes):
        obs, done = env.reset(), False
        while not done:
            obs, done = env.step(learner.act(obs, deterministic=True))
        distances.append(np.linalg.norm(env.position))
        successes += distances[-1] < 0.1
    return successes / episodes, float(np.mean(distances))


def test_csil_online_finetuning_improves_weak_bc():
    torch.set_num_threads(1)
    config = LearnerConfig(
        method='csil', seed=0,
        policy=PolicyConfig(hidden_sizes=(64, 64), num_features=64),
        critic=CriticConfig(hidden_size=64), bc=BCConfig(steps=400),
        critic_pretrain=CriticPretrainConfig(steps=300),
        replay=ReplayConfig(min_online_transitions=500, online_batch_size=128,
                            demo_batch_size=128))
    learner = Learner(2, 2, config, _demos())
    learner.pretrain_policy(progress=False)
    bc_success, bc_distance = _evaluate(learner)
    learner.start_finetuning()
    learner.pretrain_critic(progress=False)
    env = PointGoal(1)
    obs = env.reset()
    for _ in range(3000):
        action = learner.act(obs)
        next_obs, done = env.step(action)
        learner.online_replay.add(obs, action, 0.0, next_obs, False)  # time limit: bootstrap
        obs = env.reset() if done else next_obs
        if learner.ready_to_update():
            learner.update()
    csil_success, csil_distance = _evaluate(learner)
    assert bc_success <= 0.3, f'BC should be weak here, got {bc_success:.2f}'
    assert csil_success >= bc_success + 0.3, (bc_success, csil_success)
    assert csil_distance < 0.5 * bc_distance, (bc_distance, csil_distance)
