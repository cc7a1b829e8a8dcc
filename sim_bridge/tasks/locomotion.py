"""
Gymnasium v5 locomotion envs (Hopper, HalfCheetah, Walker2d, Ant) behind the task interface.

``LocomotionTask`` wraps ``gymnasium.make('<Name>-v5')``: the policy acts in [-1, 1]^d, the
wrapper maps that with ``ActionBounds.from_unit`` to the env's own torque bounds
(``action_space.low/high``), and ``info['physical_action']`` carries the applied command.
Gymnasium's TimeLimit truncates at 1000 steps; ``terminated`` is the env's own fall check
(Hopper, Walker2d, Ant; HalfCheetah never terminates). There is no success signal.

Observation: the Gymnasium observation cast to float32, with one change: Ant is built with
``include_cfrc_ext_in_observation=False`` (27 numbers instead of 105), because contact forces
are not part of a robot's published state and the policy's input must be rebuildable from
``robot_state()``. ``LocomotionTask.observation_from_state(state)`` is that rebuild:

* Hopper, Walker2d: ``concat(root_position[1:], joint_position_q, clip(concat(root_velocity,
  joint_velocity_q), -10, 10))``
* HalfCheetah: ``concat(root_position[1:], joint_position_q, root_velocity, joint_velocity_q)``
* Ant: ``concat(root_position[2:], joint_position_q, root_velocity, joint_velocity_q)``

where ``*_q`` means the actuated joints reordered from ``joint_names`` (actuator order) into
the model's joint order (they differ for Ant), and the root entries are the generalised
coordinates of the unactuated root joints (``root_joint_names``: rootx, rootz, rooty for the
planar walkers; the free joint, 7 positions xyz + quaternion wxyz and 6 velocities, for Ant).

Ant's reset normalises the free joint's quaternion: Gymnasium's reset noise is added to every
qpos entry, the quaternion's too, and its first observation would hold a non-unit quaternion
that no pose message (``base_pose``) carries. MuJoCo normalises the quaternion itself in
kinematics and after every step, so the state is physically the same; only that first
observation changes, to what the bridge's messages give.
"""

from csil_ros.core.spaces import ActionBounds
import gymnasium
import mujoco
import numpy as np

GYM_IDS = {
    'hopper': 'Hopper-v5',
    'halfcheetah': 'HalfCheetah-v5',
    'walker2d': 'Walker2d-v5',
    'ant': 'Ant-v5',
}
# Per task: how many leading root positions the observation drops (the x, or x and y,
# position) and whether velocities are clipped to +-10 as Gymnasium does.
_OBS_RULES = {
    'hopper': (1, True),
    'halfcheetah': (1, False),
    'walker2d': (1, True),
    'ant': (2, False),
}
_MAKE_KWARGS = {'ant': {'include_cfrc_ext_in_observation': False}}


class LocomotionTask(gymnasium.Wrapper):
    """Thin wrapper giving a Gymnasium locomotion env the task interface (module docstring)."""

    has_success = False  # scored by (normalised) return

    def __init__(self, name):
        """Make the Gymnasium env for task ``name`` ('hopper', 'halfcheetah', ...)."""
        if name not in GYM_IDS:
            raise ValueError(f'unknown locomotion task {name!r}; known: {", ".join(GYM_IDS)}')
        super().__init__(gymnasium.make(GYM_IDS[name], **_MAKE_KWARGS.get(name, {})))
        self.name = name
        inner = self.env.action_space
        self.action_bounds = ActionBounds(low=inner.low.tolist(), high=inner.high.tolist())
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, inner.shape, dtype=np.float32)
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, self.env.observation_space.shape, dtype=np.float32)
        self.max_episode_steps = int(self.env.spec.max_episode_steps)
        self.control_rate_hz = 1.0 / self.env.unwrapped.dt

        model = self.env.unwrapped.model
        actuated = [int(model.actuator_trnid[i, 0]) for i in range(model.nu)]
        self.joint_names = [model.joint(j).name for j in actuated]
        root = [j for j in range(model.njnt) if j not in actuated]
        self.root_joint_names = [model.joint(j).name for j in root]
        self._qpos = np.array([model.jnt_qposadr[j] for j in actuated])
        self._qvel = np.array([model.jnt_dofadr[j] for j in actuated])
        self._root_qpos = np.concatenate([_addresses(model, j, True) for j in root])
        self._root_qvel = np.concatenate([_addresses(model, j, False) for j in root])
        self._root_body = int(model.jnt_bodyid[root[0]])
        free = [j for j in root if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)]
        self._free_quaternion = _addresses(model, free[0], True)[3:] if free else None
        self._scratch = mujoco.MjData(model)

    def reset(self, *, seed=None, options=None):
        """Reset the wrapped env (a free joint's quaternion normalised); float32 observation."""
        obs, info = self.env.reset(seed=seed, options=options)
        if self._free_quaternion is not None:
            qpos = self.env.unwrapped.data.qpos
            qpos[self._free_quaternion] /= np.linalg.norm(qpos[self._free_quaternion])
            return self.observation_from_state(self.robot_state()), info
        return obs.astype(np.float32), info

    def step(self, action):
        """Map a [-1, 1] action to physical torques and step the wrapped env."""
        physical = self.action_bounds.from_unit(action)
        obs, reward, terminated, truncated, info = self.env.step(physical)
        info['physical_action'] = physical
        return obs.astype(np.float32), reward, terminated, truncated, info

    def robot_state(self):
        """
        Return the state to publish over ROS, as plain numpy.

        Keys: 'joint_position', 'joint_velocity', 'joint_effort' (joint torque from the
        actuators) of the actuated joints in ``joint_names`` order; 'base_pose' = (root body
        xyz, quaternion wxyz) in the world frame; 'root_position' and 'root_velocity' = the
        generalised coordinates of ``root_joint_names``; 'object_pose' and 'goal_position'
        are None.
        """
        data = self.env.unwrapped.data
        # Body poses in data are one physics step stale after a step, and refreshing them in
        # place would change the next step's reward (Ant reads the pose before stepping), so
        # compute them on a scratch copy.
        scratch = self._scratch
        scratch.qpos[:] = data.qpos
        mujoco.mj_kinematics(self.env.unwrapped.model, scratch)
        return {
            'joint_position': data.qpos[self._qpos].copy(),
            'joint_velocity': data.qvel[self._qvel].copy(),
            'joint_effort': data.qfrc_actuator[self._qvel].copy(),
            'base_pose': (scratch.xpos[self._root_body].copy(),
                          scratch.xquat[self._root_body].copy()),
            'root_position': data.qpos[self._root_qpos].copy(),
            'root_velocity': data.qvel[self._root_qvel].copy(),
            'object_pose': None,
            'goal_position': None,
        }

    def observation_from_state(self, state):
        """Rebuild the policy observation from ``robot_state()`` (rule in the module docstring)."""
        qpos = np.empty(self.env.unwrapped.model.nq)
        qvel = np.empty(self.env.unwrapped.model.nv)
        qpos[self._root_qpos] = state['root_position']
        qpos[self._qpos] = state['joint_position']
        qvel[self._root_qvel] = state['root_velocity']
        qvel[self._qvel] = state['joint_velocity']
        dropped, clip = _OBS_RULES[self.name]
        if clip:
            qvel = np.clip(qvel, -10.0, 10.0)
        return np.concatenate([qpos[dropped:], qvel]).astype(np.float32)


def _addresses(model, joint, positions):
    """Return the qpos (or qvel) addresses of one joint."""
    # int keys: model.jnt_type holds numpy ints, which never equal the pybind enum as dict keys.
    sizes = {int(mujoco.mjtJoint.mjJNT_FREE): (7, 6), int(mujoco.mjtJoint.mjJNT_BALL): (4, 3)}
    nq, nv = sizes.get(int(model.jnt_type[joint]), (1, 1))
    start = model.jnt_qposadr[joint] if positions else model.jnt_dofadr[joint]
    return np.arange(start, start + (nq if positions else nv))
