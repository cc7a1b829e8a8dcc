"""
Coherence (seed Definition 1, Figure 1): BC with HetStat returns to the prior off the data.

BC on a 1-D toy data set with states in [-1, 1]. The coherent reward alpha log(q/p) must be
>= 0 on demonstrated pairs, < 0 for clearly wrong actions at demonstrated states, and near 0 for
every action far out of distribution. The plain MLP policy fails the last part: its mean
extrapolates and saturates the tanh.
"""

from csil_ros.core.config import BCConfig, LearnerConfig
from csil_ros.core.data import transitions_from_episodes
from csil_ros.core.learning import Learner
from csil_ros.core.losses import coherent_reward
from csil_ros.core.spaces import coherent_alpha, uniform_prior_log_prob
import numpy as np
import pytest
import torch

FAR_STATES = (10.0, -10.0, 100.0, -100.0)
PROBE_ACTIONS = (-0.9, -0.5, 0.0, 0.5, 0.9)


def _expert(s):
    return 0.6 * np.sin(3.0 * s)


@pytest.fixture(scope='module')
def toy_demos():
    rng = np.random.default_rng(0)
    states = np.sort(rng.uniform(-1.0, 1.0, 401))
    actions = _expert(states) + 0.03 * rng.normal(size=states.shape)
    return transitions_from_episodes(
        [{'observations': states[:, None], 'actions': actions[:-1, None], 'terminal': False}])


def _train(method, demos):
    torch.set_num_threads(1)
    learner = Learner(1, 1, LearnerConfig(method=method, bc=BCConfig(steps=1500)), demos)
    learner.pretrain_policy(progress=False)
    return learner.policy


def _rewards(policy, state, actions):
    with torch.no_grad():
        dist = policy(torch.full((len(actions), 1), state))
        log_q = dist.log_prob(torch.tensor(actions, dtype=torch.float32)[:, None])
    return coherent_reward(log_q, uniform_prior_log_prob(1), coherent_alpha(1)).numpy()


def _mean_action(policy, state):
    with torch.no_grad():
        return policy(torch.tensor([[state]])).mode().item()


@pytest.fixture(scope='module')
def hetstat(toy_demos):
    return _train('csil', toy_demos)


@pytest.fixture(scope='module')
def mlp(toy_demos):
    return _train('csil_mlp', toy_demos)


@pytest.mark.parametrize('state', [-0.7, -0.2, 0.3, 0.8])
def test_reward_shaping_in_distribution(hetstat, state):
    demo_action = float(_expert(state))
    demo_r, wrong_r = _rewards(hetstat, state, [demo_action, -demo_action - 0.3 * np.sign(
        demo_action)])
    assert demo_r >= 0.0, 'demonstrated (s, a) must have a non-negative coherent reward'
    assert wrong_r < 0.0, 'a clearly wrong action at a demonstrated state must be penalised'


@pytest.mark.parametrize('state', FAR_STATES)
def test_hetstat_returns_to_the_prior_far_from_data(hetstat, state):
    assert abs(_mean_action(hetstat, state)) < 0.15
    rewards = _rewards(hetstat, state, PROBE_ACTIONS)
    assert np.all(np.abs(rewards) < 1.5), f'OOD rewards should be near 0, got {rewards}'
    with torch.no_grad():
        scale = hetstat(torch.tensor([[state]])).scale.item()
    assert scale > 0.5, 'far from data the variance returns to the prior level'


def test_mlp_policy_is_not_coherent_far_from_data(mlp):
    far_means = [abs(_mean_action(mlp, s)) for s in FAR_STATES]
    far_rewards = np.concatenate([_rewards(mlp, s, PROBE_ACTIONS) for s in FAR_STATES])
    saturated = max(far_means) > 0.5
    off_prior = np.abs(far_rewards).max() > 10.0
    assert saturated and off_prior, (
        f'the MLP policy is expected to extrapolate (means {far_means}, max |r| '
        f'{np.abs(far_rewards).max():.1f}); if it does not, this test no longer contrasts')
