"""
Task 'push': a planar 3-joint arm pushes a puck into a goal circle on a table.

Model: ``assets/push_arm.xml``. Three revolute joints about the vertical axis (link lengths
0.22, 0.20, 0.15 m, base at the origin of the table frame, x forward, y left); the fingertip
at the end of the last link is the only part of the arm that touches the puck (radius 0.035 m,
0.15 kg, sliding on slide-slide-hinge joints with viscous table friction).

Action: joint velocity commands. ``action_space`` is Box(-1, 1, (3,)); the env maps it with
``action_bounds.from_unit`` (after clipping) to rad/s in [-2, 2] per joint, the setpoint of
MuJoCo velocity actuators (shoulder, elbow, wrist). ``info['physical_action']`` is the command
actually applied, in rad/s: what a ROS command message carries.

Control: 20 Hz (``control_rate_hz``); each step holds the command for 10 physics steps of
0.005 s.

Time limit: ``max_episode_steps`` = 100 control steps (5 s). The 100th step returns
``truncated=True``; ``terminated`` is always False (the task has no terminal state).

Observation (float32, 16): ``observation_from_state`` is the definition, the env returns the
same numbers computed from the simulator::

    [0:3]   joint angles (shoulder, elbow, wrist), rad, raw (not wrapped)
    [3:6]   joint velocities, rad/s
    [6:8]   fingertip xy, m (forward kinematics of the joint angles)
    [8:10]  puck centre xy, m
    [10:12] goal centre xy, m
    [12:14] puck xy - fingertip xy
    [14:16] goal xy - puck xy

Success: ``info['success']`` is True at a step when the puck centre is within GOAL_RADIUS
(0.04 m) of the goal centre. An episode succeeds when ``info['success']`` is True at its last
step, so pushing the puck through the goal and out again is a failure.
``info['distance_to_goal']`` gives the distance in metres.

Reset distribution (uniform, all from ``reset(seed=...)``'s generator, so a seed fixes the
episode): joint angles ARM_HOME = (-1.2, 1.9, 1.0) rad +- 0.1 rad each (fingertip near
x 0.16-0.26, y 0.03-0.11, at least 9 cm from the puck); puck centre x in [0.35, 0.41],
y in [-0.05, 0.05]; goal at distance [0.06, 0.10] m from the puck in a direction uniform in
[-150, 150] degrees from +x (never straight back towards the base), redrawn until it lies
within 0.48 m of the base. Velocities start at zero.

Reward: a dense shaped reward (negative fingertip-to-puck and puck-to-goal distances plus a
bonus inside the goal) for logging and scripted-expert diagnostics only; CSIL never uses it.
"""

import os

from csil_ros.core.spaces import ActionBounds
import gymnasium
import mujoco
import numpy as np

ASSET_PATH = os.path.join(os.path.dirname(__file__), 'assets', 'push_arm.xml')
JOINT_NAMES = ['shoulder_joint', 'elbow_joint', 'wrist_joint']
LINK_LENGTHS = np.array([0.22, 0.20, 0.15])
MAX_JOINT_SPEED = 2.0  # rad/s, the velocity actuators' ctrlrange
CONTROL_RATE_HZ = 20.0
MAX_EPISODE_STEPS = 100
PUCK_RADIUS = 0.035
FINGERTIP_RADIUS = 0.012
GOAL_RADIUS = 0.04

ARM_HOME = np.array([-1.2, 1.9, 1.0])
ARM_HOME_SPREAD = 0.1
PUCK_X_RANGE = (0.35, 0.41)
PUCK_Y_RANGE = (-0.05, 0.05)
PUSH_DISTANCE_RANGE = (0.06, 0.10)
GOAL_HEADING_RANGE = (-5 * np.pi / 6, 5 * np.pi / 6)  # direction puck -> goal, from +x
GOAL_MAX_RADIUS = 0.48  # from the base: the fingertip can still get behind the puck
PUCK_MOVED = 0.01  # m: a puck displaced less than this over an episode was never pushed

OBS_DIM = 16
OBS_JOINT_POS = slice(0, 3)
OBS_JOINT_VEL = slice(3, 6)
OBS_FINGERTIP = slice(6, 8)
OBS_PUCK = slice(8, 10)
OBS_GOAL = slice(10, 12)
OBS_PUCK_FROM_TIP = slice(12, 14)
OBS_GOAL_FROM_PUCK = slice(14, 16)


def forward_kinematics(joint_position):
    """Return the fingertip xy (m) of the planar arm for joint angles (rad)."""
    angles = np.cumsum(joint_position)
    return np.array([np.dot(LINK_LENGTHS, np.cos(angles)),
                     np.dot(LINK_LENGTHS, np.sin(angles))])


def fingertip_jacobian(joint_position):
    """Return the 2x3 Jacobian d(fingertip xy)/d(joint angles)."""
    angles = np.cumsum(joint_position)
    # Column j sums the contributions of link j and every link after it.
    dx = -np.cumsum((LINK_LENGTHS * np.sin(angles))[::-1])[::-1]
    dy = np.cumsum((LINK_LENGTHS * np.cos(angles))[::-1])[::-1]
    return np.stack([dx, dy])


def observation_from_state(state):
    """
    Rebuild the observation from a ``PushTask.robot_state()`` dict (see the module docstring).

    Uses only 'joint_position', 'joint_velocity', 'object_pose' (its xyz) and 'goal_position',
    so a subscriber to JointState plus puck pose and goal messages gets the policy's input.
    """
    joint_position = np.asarray(state['joint_position'], dtype=np.float64)
    fingertip = forward_kinematics(joint_position)
    puck = np.asarray(state['object_pose'][0], dtype=np.float64)[:2]
    goal = np.asarray(state['goal_position'], dtype=np.float64)[:2]
    return np.concatenate([
        joint_position, np.asarray(state['joint_velocity'], dtype=np.float64),
        fingertip, puck, goal, puck - fingertip, goal - puck]).astype(np.float32)


def episode_outcome(observations) -> str:
    """
    Return how a push episode ended, from its observations (the reset one first).

    'success': the puck in the goal at the last step; 'reached, left': in the goal at some
    step and out at the last (pushed through it, or knocked out while holding); 'pushed,
    missed': moved but never in the goal; 'puck not moved': displaced less than PUCK_MOVED.
    """
    observations = np.asarray(observations)
    in_goal = np.linalg.norm(observations[:, OBS_GOAL_FROM_PUCK], axis=1) < GOAL_RADIUS
    if in_goal[-1]:
        return 'success'
    if in_goal.any():
        return 'reached, left'
    moved = np.linalg.norm(observations[-1, OBS_PUCK] - observations[0, OBS_PUCK])
    return 'pushed, missed' if moved >= PUCK_MOVED else 'puck not moved'


class PushTask(gymnasium.Env):
    """Planar arm pushing a puck to a goal (module docstring); reach is this arm, no puck."""

    metadata = {'render_modes': []}
    has_success = True  # info['success']; evaluations report a success rate
    success_radius = GOAL_RADIUS  # m, puck centre to goal centre

    def __init__(self):
        """Load the MJCF and precompute the addresses that step() reads."""
        self.model = mujoco.MjModel.from_xml_path(ASSET_PATH)
        self.data = mujoco.MjData(self.model)
        dt = 1.0 / CONTROL_RATE_HZ
        self._substeps = int(round(dt / self.model.opt.timestep))
        self.action_bounds = ActionBounds(
            low=[-MAX_JOINT_SPEED] * 3, high=[MAX_JOINT_SPEED] * 3)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (OBS_DIM,), dtype=np.float32)
        self.joint_names = list(JOINT_NAMES)
        self.max_episode_steps = MAX_EPISODE_STEPS
        self.control_rate_hz = CONTROL_RATE_HZ

        joint = self.model.joint
        self._arm_qpos = np.array([joint(n).qposadr[0] for n in JOINT_NAMES])
        self._arm_qvel = np.array([joint(n).dofadr[0] for n in JOINT_NAMES])
        self._puck_qpos = np.array([joint(n).qposadr[0] for n in ('puck_x', 'puck_y')])
        self._ee_site = self.model.site('ee').id
        self._goal_site = self.model.site('goal').id
        self._puck_body = self.model.body('puck').id
        self.goal = np.zeros(2)
        self._steps = 0

    def reset(self, *, seed=None, options=None):
        """Draw arm angles, puck and goal from the reset distribution (module docstring)."""
        super().reset(seed=seed)
        rng = self.np_random
        arm = ARM_HOME + rng.uniform(-ARM_HOME_SPREAD, ARM_HOME_SPREAD, 3)
        puck = np.array([rng.uniform(*PUCK_X_RANGE), rng.uniform(*PUCK_Y_RANGE)])
        while True:
            distance = rng.uniform(*PUSH_DISTANCE_RANGE)
            heading = rng.uniform(*GOAL_HEADING_RANGE)
            goal = puck + distance * np.array([np.cos(heading), np.sin(heading)])
            if np.linalg.norm(goal) <= GOAL_MAX_RADIUS:
                break
        return self._start_episode(arm, puck, goal)

    def _start_episode(self, arm, puck, goal):
        """Put the arm, puck and goal where reset drew them; return reset's (obs, info)."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._arm_qpos] = arm
        self.data.qpos[self._puck_qpos] = puck
        self.goal = goal
        self.model.site_pos[self._goal_site, :2] = goal  # only drawn, never collides
        mujoco.mj_forward(self.model, self.data)
        self._steps = 0
        return self._observation(), {'success': self._distance() < self.success_radius}

    def step(self, action):
        """Apply a [-1, 1] joint-velocity action for one 20 Hz control step."""
        physical = self.action_bounds.from_unit(action)
        self.data.ctrl[:] = physical
        mujoco.mj_step(self.model, self.data, nstep=self._substeps)
        # mj_step leaves positions-derived quantities one substep stale; refresh them.
        mujoco.mj_kinematics(self.model, self.data)
        self._steps += 1
        obs = self._observation()
        distance = self._distance()
        success = bool(distance < self.success_radius)
        reward = self._shaped_reward(obs, distance, success)
        truncated = self._steps >= MAX_EPISODE_STEPS
        info = {'success': success, 'distance_to_goal': distance, 'physical_action': physical}
        return obs, reward, False, truncated, info

    def robot_state(self):
        """
        Return the state to publish over ROS, as plain numpy.

        Keys: 'joint_position' (rad), 'joint_velocity' (rad/s), 'joint_effort' (N m, actuator
        torques) in ``joint_names`` order; 'object_pose' = (puck xyz, puck quaternion wxyz);
        'goal_position' = goal xyz on the table (z = 0). ``observation_from_state`` turns it
        into the observation.
        """
        data = self.data
        return {
            'joint_position': data.qpos[self._arm_qpos].copy(),
            'joint_velocity': data.qvel[self._arm_qvel].copy(),
            'joint_effort': data.actuator_force.copy(),
            'object_pose': (data.xpos[self._puck_body].copy(),
                            data.xquat[self._puck_body].copy()),
            'goal_position': np.array([self.goal[0], self.goal[1], 0.0]),
        }

    def _shaped_reward(self, obs, distance, success):
        return -distance - 0.5 * np.linalg.norm(obs[OBS_PUCK_FROM_TIP]) + float(success)

    def _distance(self):
        return float(np.linalg.norm(self.data.qpos[self._puck_qpos] - self.goal))

    def _observation(self):
        data = self.data
        fingertip = data.site_xpos[self._ee_site, :2]
        puck = data.xpos[self._puck_body, :2]
        return np.concatenate([
            data.qpos[self._arm_qpos], data.qvel[self._arm_qvel], fingertip, puck, self.goal,
            puck - fingertip, self.goal - puck]).astype(np.float32)
