"""
Task 'reach': the push task's planar 3-joint arm brings its fingertip to a target and holds it.

The arm, its joint-velocity action, the 20 Hz control and the 100-step time limit are push's
(``push.py``); the puck is parked out of the arm's reach (0.57 m), so nothing is touched.

Observation (float32, 12)::

    [0:3]   joint angles (shoulder, elbow, wrist), rad
    [3:6]   joint velocities, rad/s
    [6:8]   fingertip xy, m
    [8:10]  target xy, m
    [10:12] target xy - fingertip xy

Success: the fingertip within TARGET_RADIUS of the target at the last step.

Reset distribution: joint angles uniform in JOINT_RESET_RANGES; target uniform over the
annulus sector TARGET_RADIUS_RANGE x TARGET_HEADING_RANGE around the base, redrawn until it
is at least MIN_START_DISTANCE from the fingertip.

Task 'reach_narrow' (``ReachNarrowTask``) is the same arm with the targets in a small patch
(NARROW_RADIUS_RANGE x NARROW_HEADING_RANGE) and a 2 cm tolerance: ten demonstrations cover
its targets, so BC fails there from its own drift, not from interpolating between them.

Task 'reach_mid' (``ReachMidTask``) widens that patch to MID_RADIUS_RANGE x MID_HEADING_RANGE,
2.2 times its area, with the same 2 cm tolerance. It was to leave ten demonstrations as sparse
as five are on reach_narrow; BC from ten still reaches 0.46-1.00, by demonstration set.
"""

import gymnasium
import numpy as np
from sim_bridge.tasks import push

TARGET_RADIUS = 0.04  # m: success tolerance at the last step (push's GOAL_RADIUS)
JOINT_RESET_RANGES = np.array([(-1.6, -0.8), (1.2, 2.4), (0.4, 1.4)])  # rad, per joint
TARGET_RADIUS_RANGE = (0.22, 0.52)  # m from the base
TARGET_HEADING_RANGE = (-np.pi / 2, np.pi / 2)  # from +x
MIN_START_DISTANCE = 0.15  # m between the start fingertip and the target
PARKED_PUCK = np.array([-0.65, 0.0])  # out of reach of the 0.57 m arm
# reach_narrow: a 7 cm x 40 deg patch of targets and a 2 cm tolerance. BC from 10
# demonstrations ended within 2 cm in 0.23-0.96 of 200 episodes (by demonstration set and
# seed), the scripted teleoperator in 100 of 100 (README, "`reach_narrow`, push's arm
# reaching targets its demonstrations cover").
NARROW_RADIUS_RANGE = (0.33, 0.40)  # m from the base
NARROW_HEADING_RANGE = (-np.deg2rad(20.0), np.deg2rad(20.0))
NARROW_TARGET_RADIUS = 0.02  # m
NARROW_MIN_START_DISTANCE = 0.10  # m: the patch lies where the reset fingertip often is
# reach_mid: an 11 cm x 56 deg patch, 2.2 times reach_narrow's area. BC from 10 bundled
# demonstrations: 0.94-0.96; from other sets of 10, 0.46-1.00 (sim_bridge/tasks/README.md).
MID_RADIUS_RANGE = (0.31, 0.42)  # m from the base
MID_HEADING_RANGE = (-np.deg2rad(28.0), np.deg2rad(28.0))

OBS_DIM = 12
OBS_JOINT_POS = slice(0, 3)
OBS_JOINT_VEL = slice(3, 6)
OBS_FINGERTIP = slice(6, 8)
OBS_TARGET = slice(8, 10)
OBS_TARGET_FROM_TIP = slice(10, 12)


def episode_outcome(observations, radius: float) -> str:
    """Return 'success' if the fingertip ends within ``radius`` of the target, else 'missed'."""
    last = np.asarray(observations)[-1]
    return 'success' if np.linalg.norm(last[OBS_TARGET_FROM_TIP]) < radius else 'missed'


class ReachTask(push.PushTask):
    """Planar arm reaching a target point and holding it (module docstring)."""

    success_radius = TARGET_RADIUS  # m, fingertip to target
    target_radius_range = TARGET_RADIUS_RANGE  # m from the base
    target_heading_range = TARGET_HEADING_RANGE  # rad from +x
    min_start_distance = MIN_START_DISTANCE  # m, start fingertip to target

    def __init__(self):
        """Build push's arm and table; only the observation differs."""
        super().__init__()
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (OBS_DIM,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        """Draw joint angles and a target from the reset distribution; park the puck."""
        gymnasium.Env.reset(self, seed=seed)
        rng = self.np_random
        arm = rng.uniform(JOINT_RESET_RANGES[:, 0], JOINT_RESET_RANGES[:, 1])
        tip = push.forward_kinematics(arm)
        while True:
            radius = rng.uniform(*self.target_radius_range)
            heading = rng.uniform(*self.target_heading_range)
            goal = radius * np.array([np.cos(heading), np.sin(heading)])
            if np.linalg.norm(goal - tip) >= self.min_start_distance:
                break
        return self._start_episode(arm, PARKED_PUCK, goal)

    def _shaped_reward(self, obs, distance, success):
        return -distance + float(success)

    def _distance(self):
        return float(np.linalg.norm(self.data.site_xpos[self._ee_site, :2] - self.goal))

    def _observation(self):
        data = self.data
        fingertip = data.site_xpos[self._ee_site, :2]
        return np.concatenate([
            data.qpos[self._arm_qpos], data.qvel[self._arm_qvel], fingertip, self.goal,
            self.goal - fingertip]).astype(np.float32)


class ReachNarrowTask(ReachTask):
    """Reach with the targets in a small patch and a 2 cm tolerance (module docstring)."""

    success_radius = NARROW_TARGET_RADIUS
    target_radius_range = NARROW_RADIUS_RANGE
    target_heading_range = NARROW_HEADING_RANGE
    min_start_distance = NARROW_MIN_START_DISTANCE


class ReachMidTask(ReachNarrowTask):
    """Reach_narrow with its patch of targets widened 2.2 times (module docstring)."""

    target_radius_range = MID_RADIUS_RANGE
    target_heading_range = MID_HEADING_RANGE
