"""Tests of the 'push' task, its scripted expert and the task registry (and its default)."""

import mujoco
import numpy as np
import pytest

from sim_bridge.tasks import DEFAULT_TASK, episode_outcome, make_expert, make_task, TASK_NAMES
from sim_bridge.tasks import push
from sim_bridge.tasks.push_expert import EXPERT_STYLES, PushExpert


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    trajectory = [obs]
    for action in actions:
        obs, *_ = env.step(action)
        trajectory.append(obs)
    return np.stack(trajectory)


def test_registry_names_and_default():
    assert DEFAULT_TASK == 'reach'  # the default experiment's (README, "`reach`")
    assert set(TASK_NAMES) == {'push', 'reach', 'reach_narrow', 'reach_mid', 'hopper',
                               'halfcheetah', 'walker2d', 'ant'}
    assert isinstance(make_task('push').unwrapped, push.PushTask)


def test_unknown_task_lists_known_names():
    with pytest.raises(ValueError) as error:
        make_task('pusher')
    for name in TASK_NAMES:
        assert name in str(error.value)


def test_spaces_and_attributes():
    env = make_task('push', seed=0)
    assert env.action_space.shape == (3,) and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    assert env.observation_space.shape == (push.OBS_DIM,)
    assert env.observation_space.dtype == np.float32
    assert env.action_bounds.low == (-2.0,) * 3 and env.action_bounds.high == (2.0,) * 3
    assert env.joint_names == ['shoulder_joint', 'elbow_joint', 'wrist_joint']
    assert env.max_episode_steps == 100
    assert env.control_rate_hz == 20.0
    # The control step really lasts 1 / control_rate_hz of simulated time.
    before = env.data.time
    env.step(np.zeros(3))
    assert env.data.time - before == pytest.approx(1.0 / env.control_rate_hz)
    obs, _ = env.reset(seed=1)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)


def test_same_seed_same_trajectory_and_different_seeds_differ():
    actions = np.random.default_rng(0).uniform(-1.2, 1.2, (100, 3)).astype(np.float32)
    first = _rollout(make_task('push'), 7, actions)
    second = _rollout(make_task('push'), 7, actions)
    assert np.array_equal(first, second)
    other = _rollout(make_task('push'), 8, actions)
    assert not np.allclose(first[0], other[0])


def test_reset_distribution_stays_in_stated_ranges():
    env = make_task('push')
    for seed in range(200):
        obs, info = env.reset(seed=seed)
        assert np.all(np.abs(obs[push.OBS_JOINT_POS] - push.ARM_HOME) <= push.ARM_HOME_SPREAD)
        puck, goal = obs[push.OBS_PUCK], obs[push.OBS_GOAL]
        assert push.PUCK_X_RANGE[0] <= puck[0] <= push.PUCK_X_RANGE[1]
        assert push.PUCK_Y_RANGE[0] <= puck[1] <= push.PUCK_Y_RANGE[1]
        low, high = push.PUSH_DISTANCE_RANGE
        assert low - 1e-6 <= np.linalg.norm(goal - puck) <= high + 1e-6
        heading = np.arctan2(goal[1] - puck[1], goal[0] - puck[0])
        assert push.GOAL_HEADING_RANGE[0] - 1e-5 <= heading <= push.GOAL_HEADING_RANGE[1] + 1e-5
        assert np.linalg.norm(goal) <= push.GOAL_MAX_RADIUS + 1e-6
        assert not info['success']


def test_out_of_range_actions_are_clipped_to_bounds():
    env = make_task('push', seed=0)
    _, _, _, _, info = env.step(np.array([5.0, -3.0, 0.5], dtype=np.float32))
    np.testing.assert_allclose(info['physical_action'], [2.0, -2.0, 1.0])
    np.testing.assert_allclose(env.data.ctrl, [2.0, -2.0, 1.0])
    for action in np.random.default_rng(1).normal(0.0, 3.0, (20, 3)):
        _, _, _, _, info = env.step(action)
        assert np.all(np.abs(info['physical_action']) <= 2.0)


def test_truncates_at_max_episode_steps_without_terminating():
    env = make_task('push', seed=0)
    for step in range(1, env.max_episode_steps + 1):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert terminated is False
        assert truncated == (step == env.max_episode_steps)
        assert isinstance(info['success'], bool) and np.isfinite(reward)


def test_observation_rebuilt_from_robot_state():
    env = make_task('push')
    obs, _ = env.reset(seed=3)
    actions = np.random.default_rng(2).uniform(-1.0, 1.0, (60, 3))
    for action in actions:
        state = env.robot_state()
        assert set(state) == {'joint_position', 'joint_velocity', 'joint_effort', 'object_pose',
                              'goal_position'}
        np.testing.assert_allclose(push.observation_from_state(state), obs, atol=1e-6)
        xyz, quat = state['object_pose']
        assert xyz.shape == (3,) and quat.shape == (4,)
        assert np.linalg.norm(quat) == pytest.approx(1.0)
        obs, *_ = env.step(action)


def test_forward_kinematics_and_jacobian_match_mujoco():
    env = make_task('push', seed=0)
    q = np.array([0.3, -1.1, 0.7])
    env.data.qpos[:3] = q
    mujoco.mj_forward(env.model, env.data)
    site = env.model.site('ee').id
    np.testing.assert_allclose(push.forward_kinematics(q), env.data.site_xpos[site, :2],
                               atol=1e-12)
    jacp = np.zeros((3, env.model.nv))
    mujoco.mj_jacSite(env.model, env.data, jacp, None, site)
    np.testing.assert_allclose(push.fingertip_jacobian(q), jacp[:2, :3], atol=1e-12)


@pytest.mark.parametrize('style', sorted(EXPERT_STYLES))
def test_scripted_expert_succeeds_at_least_95_percent(style):
    env = make_task('push')
    expert = make_expert('push', env, style)
    successes, turns = [], set()
    for episode in range(100):
        obs, _ = env.reset(seed=episode)
        expert.reset(10_000 + episode)
        turns.add(expert.turn)
        truncated = False
        while not truncated:
            action = expert.act(obs)
            assert action.shape == (3,) and np.all(np.abs(action) <= 1.0)
            obs, _, _, truncated, info = env.step(action)
        successes.append(info['success'])
    assert np.mean(successes) >= 0.95
    assert turns == {1.0, -1.0}


def _noiseless_actions(style, history_seed, observations):
    """Actions of a noise- and pause-free expert on observations, after its own episode."""
    env = make_task('push')
    expert = PushExpert(env, rng=history_seed, noise_std=0.0, pause_prob=0.0,
                        **{k: v for k, v in EXPERT_STYLES[style].items() if k == 'memory'})
    obs, _ = env.reset(seed=history_seed)
    for _ in range(60):  # a history of its own: phase and per-episode draws set
        obs = env.step(expert.act(obs))[0]
    return np.stack([expert.act(o) for o in observations])


def test_markov_expert_acts_on_the_observation_alone():
    env = make_task('push')
    observations, obs = [], env.reset(seed=21)[0]
    expert = make_expert('push', env, 'markov')
    expert.reset(21)
    for _ in range(100):
        observations.append(obs)
        obs = env.step(expert.act(obs))[0]
    for style, same in (('markov', True), ('teleoperator', False)):
        a, b = (_noiseless_actions(style, seed, observations) for seed in (1, 2))
        assert np.allclose(a, b) == same, style
    with pytest.raises(ValueError, match='known: teleoperator, markov'):
        make_expert('push', env, 'jittery')


def test_expert_is_reproducible_from_its_seed():
    env = make_task('push')
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        expert = PushExpert(env, rng=11)
        actions = []
        for _ in range(40):
            actions.append(expert.act(obs))
            obs, *_ = env.step(actions[-1])
        runs.append(np.stack(actions))
    assert np.array_equal(runs[0], runs[1])


def test_episode_outcomes_from_real_trajectories():
    env = make_task('push')
    obs, _ = env.reset(seed=3)
    expert = PushExpert(env, rng=3)
    trajectory, successes = [obs], []
    for _ in range(env.max_episode_steps):
        obs, _, _, _, info = env.step(expert.act(obs))
        trajectory.append(obs)
        successes.append(info['success'])
    trajectory = np.stack(trajectory)
    assert successes[-1]
    assert push.episode_outcome(trajectory) == 'success'
    # Played backwards the puck starts in the goal and ends where it was put down: pushed out.
    assert push.episode_outcome(trajectory[::-1]) == 'reached, left'
    # Cut before the puck first enters the goal: it moved (centimetres), it never arrived.
    first_in_goal = 1 + successes.index(True)
    assert push.episode_outcome(trajectory[:first_in_goal]) == 'pushed, missed'
    still = _rollout(env, 3, [np.zeros(3)] * env.max_episode_steps)
    assert push.episode_outcome(still) == 'puck not moved'
    assert episode_outcome('push', {'observations': still, 'terminal': False}) == 'puck not moved'
    assert episode_outcome('hopper', {'observations': still, 'terminal': True}) == 'fell'
    assert episode_outcome('ant', {'observations': still, 'terminal': False}) == 'time limit'
    with pytest.raises(ValueError, match='known tasks'):
        episode_outcome('pusher', {'observations': still, 'terminal': False})
