"""Tests of the 'reach' task (push's arm, no puck) and its scripted teleoperator."""

import numpy as np
import pytest
from sim_bridge.tasks import episode_outcome, episode_parameters, make_expert, make_task, push
from sim_bridge.tasks import reach


def _expert_episode(env, seed):
    expert = make_expert('reach', env)
    expert.reset(seed)
    obs, _ = env.reset(seed=seed)
    observations, info = [obs], {}
    for _ in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        observations.append(obs)
        assert not terminated
    assert truncated
    return np.stack(observations), info


def test_spaces_layout_and_reset_distribution():
    env = make_task('reach', seed=0)
    assert env.action_space.shape == (3,) and env.observation_space.shape == (reach.OBS_DIM,)
    assert env.joint_names == push.JOINT_NAMES and env.max_episode_steps == 100
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        low, high = reach.JOINT_RESET_RANGES.T
        assert np.all(obs[reach.OBS_JOINT_POS] >= low) and np.all(obs[reach.OBS_JOINT_POS] <= high)
        target, tip = obs[reach.OBS_TARGET], obs[reach.OBS_FINGERTIP]
        assert tip == pytest.approx(push.forward_kinematics(obs[reach.OBS_JOINT_POS]), abs=1e-5)
        assert obs[reach.OBS_TARGET_FROM_TIP] == pytest.approx(target - tip, abs=1e-6)
        radius = np.linalg.norm(target)
        assert reach.TARGET_RADIUS_RANGE[0] <= radius <= reach.TARGET_RADIUS_RANGE[1] + 1e-6
        assert np.linalg.norm(target - tip) >= reach.MIN_START_DISTANCE - 1e-6
        assert episode_parameters('reach', obs) == pytest.approx(target)


def test_same_seed_same_trajectory():
    actions = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)
    runs = []
    for _ in range(2):
        env = make_task('reach')
        obs, _ = env.reset(seed=5)
        runs.append([obs] + [env.step(a)[0] for a in actions])
    assert np.array_equal(np.stack(runs[0]), np.stack(runs[1]))


def test_expert_succeeds_and_never_touches_the_parked_puck():
    env = make_task('reach')
    outcomes = []
    for seed in range(20):
        observations, info = _expert_episode(env, seed)
        outcomes.append(episode_outcome('reach', {'observations': observations,
                                                  'terminal': False}))
        assert (outcomes[-1] == 'success') == info['success']
        assert env.robot_state()['object_pose'][0][:2] == pytest.approx(reach.PARKED_PUCK)
    assert outcomes.count('success') >= 19  # the issue asks >= 95 % of a scripted expert


def test_expert_draws_both_postures_and_pauses():
    env = make_task('reach')
    expert = make_expert('reach', env)
    postures = set()
    for seed in range(20):
        expert.reset(seed)
        postures.add(tuple(expert._posture))
    assert len(postures) == 2  # two ways to hold the same fingertip position
    observations, _ = _expert_episode(env, 3)
    assert np.linalg.norm(observations[-1][reach.OBS_JOINT_VEL]) < 0.5  # it holds still


def _random_policy_successes(task, episodes=20):
    env = make_task(task, seed=0)
    rng = np.random.default_rng(0)
    successes = 0
    for seed in range(episodes):
        env.reset(seed=seed)
        for _ in range(env.max_episode_steps):
            _, _, _, _, info = env.step(rng.uniform(-1, 1, 3))
        successes += info['success']
    return successes


def test_a_random_policy_rarely_succeeds():
    assert _random_policy_successes('reach') <= 2


PATCHES = {'reach_narrow': (reach.NARROW_RADIUS_RANGE, reach.NARROW_HEADING_RANGE),
           'reach_mid': (reach.MID_RADIUS_RANGE, reach.MID_HEADING_RANGE)}


@pytest.mark.parametrize('name', sorted(PATCHES))
def test_patch_tasks_draw_targets_in_their_patch_and_score_at_two_centimetres(name):
    env = make_task(name, seed=0)
    radii, headings = [], []
    for seed in range(50):
        obs, _ = env.reset(seed=seed)
        target, tip = obs[reach.OBS_TARGET], obs[reach.OBS_FINGERTIP]
        radii.append(np.linalg.norm(target))
        headings.append(np.arctan2(target[1], target[0]))
        assert np.linalg.norm(target - tip) >= reach.NARROW_MIN_START_DISTANCE - 1e-6
    (low, high), (_, max_heading) = PATCHES[name]
    assert low - 1e-6 <= min(radii) and max(radii) <= high + 1e-6
    assert max(np.abs(headings)) <= max_heading + 1e-6
    # The draws spread over the patch, not a corner of it.
    assert max(radii) - min(radii) > 0.7 * (high - low)
    assert max(headings) - min(headings) > 1.4 * max_heading
    # 3 cm from the target is a success of 'reach' (4 cm) and a miss here (2 cm).
    offset = np.zeros((1, reach.OBS_DIM))
    offset[0, reach.OBS_TARGET_FROM_TIP] = (0.03, 0.0)
    episode = {'observations': offset, 'terminal': False}
    assert episode_outcome('reach', episode) == 'success'
    assert episode_outcome(name, episode) == 'missed'


def test_reach_mid_patch_holds_reach_narrow_s_and_is_twice_its_area():
    def area(radii, headings):
        return (radii[1] ** 2 - radii[0] ** 2) * (headings[1] - headings[0]) / 2
    narrow, mid = (area(*PATCHES[name]) for name in ('reach_narrow', 'reach_mid'))
    assert 2.0 < mid / narrow < 2.5
    assert reach.MID_RADIUS_RANGE[0] < reach.NARROW_RADIUS_RANGE[0]
    assert reach.NARROW_RADIUS_RANGE[1] < reach.MID_RADIUS_RANGE[1]


@pytest.mark.parametrize('name', sorted(PATCHES))
def test_patch_task_expert_succeeds_and_a_random_policy_does_not(name):
    env = make_task(name)
    expert_successes = 0
    for seed in range(20):
        _, info = _expert_episode(env, seed)
        expert_successes += info['success']
    assert expert_successes >= 19
    assert _random_policy_successes(name) <= 1
