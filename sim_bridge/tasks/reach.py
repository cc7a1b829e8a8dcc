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
"""

from csil_ros.core.spaces import ActionBounds
import gymnasium
import mujoco
import numpy as np
from sim_bridge.tasks import push

TARGET_RADIUS = 0.04  # m: success tolerance at the last step (push's GOAL_RADIUS)
JOINT_RESET_RANGES = np.array([(-1.6, -0.8), (1.2, 2.4), (0.4, 1.4)])  # rad, per joint
TARGET_RADIUS_RANGE = (0.22, 0.52)  # m from the base
TARGET_HEADING_RANGE = (-np.pi / 2, np.pi / 2)  # from +x
MIN_START_DISTANCE = 0.15  # m between the start fingertip and the target
PARKED_PUCK = np.array([-0.65, 0.0])  # out of reach of the 0.57 m arm

OBS_DIM = 12
OBS_JOINT_POS = slice(0, 3)
OBS_JOINT_VEL = slice(3, 6)
OBS_FINGERTIP = slice(6, 8)
OBS_TARGET = slice(8, 10)
OBS_TARGET_FROM_TIP = slice(10, 12)


def episode_outcome(observations) -> str:
    """Return 'success' if the fingertip ends within TARGET_RADIUS of the target, else 'missed'."""
    last = np.asarray(observations)[-1]
    return 'success' if np.linalg.norm(last[OBS_TARGET_FROM_TIP]) < TARGET_RADIUS else 'missed'


class ReachTask(gymnasium.Env):
    """Planar arm reaching a target point and holding it (module docstring)."""

    metadata = {'render_modes': []}
    has_success = True

    def __init__(self):
        """Load push's MJCF (the puck parked) and precompute the addresses step() reads."""
        self.model = mujoco.MjModel.from_xml_path(push.ASSET_PATH)
        self.data = mujoco.MjData(self.model)
        self._substeps = int(round(1.0 / push.CONTROL_RATE_HZ / self.model.opt.timestep))
        self.action_bounds = ActionBounds(
            low=[-push.MAX_JOINT_SPEED] * 3, high=[push.MAX_JOINT_SPEED] * 3)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (OBS_DIM,), dtype=np.float32)
        self.joint_names = list(push.JOINT_NAMES)
        self.max_episode_steps = push.MAX_EPISODE_STEPS
        self.control_rate_hz = push.CONTROL_RATE_HZ
        joint = self.model.joint
        self._arm_qpos = np.array([joint(n).qposadr[0] for n in push.JOINT_NAMES])
        self._arm_qvel = np.array([joint(n).dofadr[0] for n in push.JOINT_NAMES])
        self._puck_qpos = np.array([joint(n).qposadr[0] for n in ('puck_x', 'puck_y')])
        self._ee_site = self.model.site('ee').id
        self._goal_site = self.model.site('goal').id
        self._puck_body = self.model.body('puck').id
        self.goal = np.zeros(2)
        self._steps = 0

    def reset(self, *, seed=None, options=None):
        """Draw joint angles and a target from the reset distribution."""
        super().reset(seed=seed)
        rng = self.np_random
        arm = rng.uniform(JOINT_RESET_RANGES[:, 0], JOINT_RESET_RANGES[:, 1])
        tip = push.forward_kinematics(arm)
        while True:
            radius = rng.uniform(*TARGET_RADIUS_RANGE)
            heading = rng.uniform(*TARGET_HEADING_RANGE)
            goal = radius * np.array([np.cos(heading), np.sin(heading)])
            if np.linalg.norm(goal - tip) >= MIN_START_DISTANCE:
                break
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._arm_qpos] = arm
        self.data.qpos[self._puck_qpos] = PARKED_PUCK
        self.goal = goal
        self.model.site_pos[self._goal_site, :2] = goal
        mujoco.mj_forward(self.model, self.data)
        self._steps = 0
        return self._observation(), {'success': self._distance() < TARGET_RADIUS}

    def step(self, action):
        """Apply a [-1, 1] joint-velocity action for one 20 Hz control step."""
        physical = self.action_bounds.from_unit(action)
        self.data.ctrl[:] = physical
        mujoco.mj_step(self.model, self.data, nstep=self._substeps)
        mujoco.mj_kinematics(self.model, self.data)
        self._steps += 1
        obs = self._observation()
        distance = self._distance()
        success = bool(distance < TARGET_RADIUS)
        truncated = self._steps >= self.max_episode_steps
        info = {'success': success, 'distance_to_goal': distance, 'physical_action': physical}
        return obs, -distance + float(success), False, truncated, info

    def robot_state(self):
        """Return the state to publish over ROS (push's keys; the puck is the parked one)."""
        data = self.data
        return {
            'joint_position': data.qpos[self._arm_qpos].copy(),
            'joint_velocity': data.qvel[self._arm_qvel].copy(),
            'joint_effort': data.actuator_force.copy(),
            'object_pose': (data.xpos[self._puck_body].copy(),
                            data.xquat[self._puck_body].copy()),
            'goal_position': np.array([self.goal[0], self.goal[1], 0.0]),
        }

    def _distance(self):
        return float(np.linalg.norm(self.data.site_xpos[self._ee_site, :2] - self.goal))

    def _observation(self):
        data = self.data
        fingertip = data.site_xpos[self._ee_site, :2]
        return np.concatenate([
            data.qpos[self._arm_qpos], data.qvel[self._arm_qvel], fingertip, self.goal,
            self.goal - fingertip]).astype(np.float32)
