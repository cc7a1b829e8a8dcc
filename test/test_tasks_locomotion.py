"""Tests of the Gymnasium locomotion tasks behind the task interface."""

import numpy as np
import pytest

from sim_bridge.tasks import make_task
from sim_bridge.tasks.locomotion import GYM_IDS, LocomotionTask

NAMES = sorted(GYM_IDS)
ACTION_DIMS = {'hopper': 3, 'halfcheetah': 6, 'walker2d': 6, 'ant': 8}
OBS_DIMS = {'hopper': 11, 'halfcheetah': 17, 'walker2d': 17, 'ant': 27}


@pytest.mark.parametrize('name', NAMES)
def test_construction_and_attributes(name):
    env = make_task(name, seed=0)
    assert isinstance(env, LocomotionTask)
    dim = ACTION_DIMS[name]
    assert env.action_space.shape == (dim,) and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    assert env.observation_space.shape == (OBS_DIMS[name],)
    assert env.observation_space.dtype == np.float32
    inner = env.unwrapped.action_space
    np.testing.assert_array_equal(env.action_bounds.low, inner.low)
    np.testing.assert_array_equal(env.action_bounds.high, inner.high)
    assert len(env.joint_names) == dim and len(set(env.joint_names)) == dim
    assert not set(env.joint_names) & set(env.root_joint_names)
    assert env.max_episode_steps == 1000
    assert env.control_rate_hz == pytest.approx(1.0 / env.unwrapped.dt)


@pytest.mark.parametrize('name', NAMES)
def test_action_mapping_and_steps(name):
    env = make_task(name, seed=0)
    low, high = np.array(env.action_bounds.low), np.array(env.action_bounds.high)
    dim = env.action_bounds.dim
    for unit, expected in ((np.ones(dim), high), (-np.ones(dim), low),
                           (np.zeros(dim), 0.5 * (low + high)),
                           (np.full(dim, 4.0), high), (np.full(dim, -9.0), low)):
        obs, reward, terminated, truncated, info = env.step(unit.astype(np.float32))
        np.testing.assert_allclose(info['physical_action'], expected)
        assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape
        assert np.isfinite(reward) and isinstance(terminated, bool) and not truncated


@pytest.mark.parametrize('name', NAMES)
def test_observation_rebuilt_from_robot_state(name):
    env = make_task(name)
    obs, _ = env.reset(seed=4)
    for action in np.random.default_rng(0).uniform(-1.0, 1.0, (30, env.action_bounds.dim)):
        state = env.robot_state()
        assert state['object_pose'] is None and state['goal_position'] is None
        xyz, quat = state['base_pose']
        assert xyz.shape == (3,) and np.linalg.norm(quat) == pytest.approx(1.0)
        assert state['joint_position'].shape == (len(env.joint_names),)
        np.testing.assert_allclose(env.observation_from_state(state), obs, atol=1e-6)
        obs, _, terminated, _, _ = env.step(action)
        if terminated:
            obs, _ = env.reset()


@pytest.mark.parametrize('name', NAMES)
def test_same_seed_same_trajectory(name):
    actions = np.random.default_rng(1).uniform(-1.0, 1.0, (20, ACTION_DIMS[name]))
    runs = []
    for seed in (3, 3, 4):
        env = make_task(name)
        trajectory = [env.reset(seed=seed)[0]]
        trajectory += [env.step(action)[0] for action in actions]
        runs.append(np.stack(trajectory))
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_truncates_at_1000_steps_without_terminating():
    env = make_task('halfcheetah', seed=0)  # HalfCheetah has no fall, so it runs to the limit
    zero = np.zeros(env.action_bounds.dim, dtype=np.float32)
    for step in range(1, env.max_episode_steps + 1):
        _, _, terminated, truncated, _ = env.step(zero)
        assert not terminated
        assert truncated == (step == env.max_episode_steps)


def test_hopper_fall_terminates():
    env = make_task('hopper', seed=0)
    terminated = False
    for _ in range(200):
        _, _, terminated, truncated, _ = env.step(np.ones(3, dtype=np.float32))
        if terminated:
            break
    assert terminated and not truncated
