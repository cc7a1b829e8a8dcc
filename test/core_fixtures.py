"""Small shared builders for the core tests (not a test module)."""

from csil_ros.core.config import (BCConfig, CriticConfig, CriticPretrainConfig, LearnerConfig,
                                  PolicyConfig, ReplayConfig)
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.learning import Learner
import numpy as np

OBS_DIM, ACTION_DIM = 6, 2


def random_demos(seed=0, episodes=4, steps=30):
    rng = np.random.default_rng(seed)
    return transitions_from_episodes([
        {'observations': rng.normal(size=(steps + 1, OBS_DIM)),
         'actions': np.tanh(rng.normal(size=(steps, ACTION_DIM))),
         'terminal': bool(i % 2)} for i in range(episodes)])


def small_config(method='csil', seed=0):
    """Return a config with small networks so tests run in seconds."""
    return LearnerConfig(
        method=method, seed=seed,
        policy=PolicyConfig(hidden_sizes=(32, 32), num_features=32),
        critic=CriticConfig(hidden_size=32), bc=BCConfig(steps=20, batch_size=32),
        critic_pretrain=CriticPretrainConfig(steps=10, batch_size=32),
        replay=ReplayConfig(online_batch_size=32, demo_batch_size=32,
                            min_online_transitions=64))


def fill_online(learner, count=200, seed=1):
    rng = np.random.default_rng(seed)
    learner.online_replay.add(
        rng.normal(size=(count, OBS_DIM)), np.tanh(rng.normal(size=(count, ACTION_DIM))),
        rng.normal(size=count), rng.normal(size=(count, OBS_DIM)), rng.random(count) < 0.05)


def ready_learner(method='csil', seed=0):
    """Return a learner after Phases 1 and 2 with a filled online buffer."""
    learner = Learner(OBS_DIM, ACTION_DIM, small_config(method, seed),
                      random_demos() if method != 'sac' else None)
    if method != 'sac':
        learner.pretrain_policy(progress=False)
    learner.start_finetuning()
    if learner.coherent:
        learner.pretrain_critic(progress=False)
    fill_online(learner)
    return learner
