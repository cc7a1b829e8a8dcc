"""
Every ROS message of the bridge, built from a task's ``robot_state()``: one module for both.

The bridge node publishes these objects and the demonstration recorder serialises the very same
objects into bags, so a recorded bag carries what the live bridge sends. Topics, relative to the
node namespace:

* ``joint_states`` sensor_msgs/JointState: ``env.joint_names`` (actuated, action order) with
  position, velocity and effort; locomotion tasks append their one-dof root joints (rootx,
  rootz, rooty: unactuated, effort 0), which the observation needs.
* push: ``puck_pose`` geometry_msgs/PoseStamped and ``goal_point`` geometry_msgs/PointStamped,
  frame 'table'. Locomotion: ``base_pose`` PoseStamped (root body, frame 'world') and, for a
  free-floating base (Ant), ``base_twist`` TwistStamped: the free joint's velocity as MuJoCo
  defines it (linear in the world frame, angular in the body frame).
* ``command`` std_msgs/Float64MultiArray (subscribed): joint velocities or torques in physical
  units; a layout is optional, and when given its first dimension's label is the joint names
  joined by commas.
* ``episode_event`` std_msgs/String: JSON, ``{"event": "start", "episode": n}`` and
  ``{"event": "end", "episode", "success", "return", "terminated", "truncated", "steps"}``.
* ``/diagnostics`` diagnostic_msgs/DiagnosticArray.

Arrays go into message fields as ``array.array('d', ...)``, which rclpy stores as is; lists and
numpy arrays are checked element by element (measured for 3 / 30 / 1000 doubles: array 0.39 /
0.41 / 0.65 us, list comprehension 1.0 / 2.7 / 92 us, numpy 0.86 / 2.6 / 88 us).
"""

import array
from dataclasses import dataclass
import json

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseStamped, TwistStamped
import mujoco
import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                QosReliability, QosTime)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

SECOND = 1_000_000_000

# Every topic: RELIABLE, KEEP_LAST 10, VOLATILE. Reliable because a lockstep learner answers
# each observation with one command: a lost observation or command stalls the loop for good, and
# a lost episode event merges two episodes. Depth 10 absorbs the bursts (last observation, end
# event, next start event and first observation within a millisecond) while a slow reader
# catches up; VOLATILE because a late joiner must not act on stale states (lockstep republishes
# the first observation instead). It is also what ros2_control's command subscribers use, so the
# same senders match. Measured (realtime at 200 Hz for 4 s, a reader stalling 20 ms every 100
# messages): RELIABLE depth 10 got 762 of 762 joint states, BEST_EFFORT depth 10 761, and depth 1
# lost a fifth (617 reliable, 612 best effort).
QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                 reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

COMMAND_TOPIC = 'command'
EVENT_TOPIC = 'episode_event'
DIAGNOSTICS_TOPIC = '/diagnostics'


@dataclass(frozen=True)
class Topic:
    """One topic the bridge publishes or the recorder writes."""

    name: str  # relative to the node namespace (bags store it with a leading '/')
    msgtype: str  # ROS 2 type name, e.g. 'sensor_msgs/msg/JointState'
    cls: type  # the rclpy message class


COMMAND = Topic(COMMAND_TOPIC, 'std_msgs/msg/Float64MultiArray', Float64MultiArray)
EVENT = Topic(EVENT_TOPIC, 'std_msgs/msg/String', String)
_JOINT_STATES = Topic('joint_states', 'sensor_msgs/msg/JointState', JointState)
_PUCK = Topic('puck_pose', 'geometry_msgs/msg/PoseStamped', PoseStamped)
_GOAL = Topic('goal_point', 'geometry_msgs/msg/PointStamped', PointStamped)
_BASE = Topic('base_pose', 'geometry_msgs/msg/PoseStamped', PoseStamped)
_TWIST = Topic('base_twist', 'geometry_msgs/msg/TwistStamped', TwistStamped)


def doubles(values):
    """Return ``values`` as array.array('d'): the fast way into a message's float64 field."""
    return array.array('d', np.ascontiguousarray(values, dtype=np.float64).tobytes())


def stamp(ns):
    """Return a builtin_interfaces/Time for nanoseconds since the epoch."""
    sec, nanosec = divmod(int(ns), SECOND)
    return Time(sec=sec, nanosec=nanosec)


def stamp_ns(time_msg):
    """Return the nanoseconds of a builtin_interfaces/Time."""
    return time_msg.sec * SECOND + time_msg.nanosec


def _set_pose(pose, position, quaternion_wxyz):
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = w, x, y, z


class StateMessages:
    """The observation topics of one task and their messages for a ``robot_state()``."""

    def __init__(self, env):
        """Work out the task's topics and JointState layout (actuated joints, then roots)."""
        self.joint_names = list(env.joint_names)
        self._roots, self._free = [], None  # root coordinate indices in JointState / twist
        if hasattr(env, 'root_joint_names'):
            self._locomotion(env)
            self.topics = [_JOINT_STATES, _BASE] + ([_TWIST] if self._free else [])
            self.frame_id = 'world'
        else:
            self.topics = [_JOINT_STATES, _PUCK, _GOAL]
            self.frame_id = 'table'
        self._zeros = np.zeros(len(self._roots))

    def _locomotion(self, env):
        """Place one-dof root joints in JointState; a free joint goes to base_pose/base_twist."""
        model = env.unwrapped.model
        position = 0
        for name in env.root_joint_names:
            kind = int(model.joint(name).type[0])
            if kind == int(mujoco.mjtJoint.mjJNT_FREE):
                self._free = (position, position + 7)
                position += 7
            elif kind in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                self.joint_names.append(name)
                self._roots.append(position)
                position += 1
            else:
                raise ValueError(f'root joint {name!r} of type {kind} cannot be published')

    def messages(self, state, ns):
        """Return [(Topic, message)] for a robot_state() dict, every header stamped ``ns``."""
        time_msg = stamp(ns)
        joints = JointState()
        joints.header.stamp = time_msg
        joints.name = self.joint_names
        position, velocity = state['joint_position'], state['joint_velocity']
        effort = state['joint_effort']
        if self._roots:
            position = np.concatenate([position, state['root_position'][self._roots]])
            velocity = np.concatenate([velocity, state['root_velocity'][self._roots]])
            effort = np.concatenate([effort, self._zeros])
        joints.position, joints.velocity = doubles(position), doubles(velocity)
        joints.effort = doubles(effort)
        out = [(_JOINT_STATES, joints)]
        if state.get('object_pose') is not None:
            puck = PoseStamped()
            puck.header.stamp, puck.header.frame_id = time_msg, self.frame_id
            _set_pose(puck.pose, *state['object_pose'])
            goal = PointStamped()
            goal.header.stamp, goal.header.frame_id = time_msg, self.frame_id
            goal.point.x, goal.point.y, goal.point.z = (float(v) for v in state['goal_position'])
            out += [(_PUCK, puck), (_GOAL, goal)]
        if state.get('base_pose') is not None:
            base = PoseStamped()
            base.header.stamp, base.header.frame_id = time_msg, self.frame_id
            _set_pose(base.pose, *state['base_pose'])
            out.append((_BASE, base))
        if self._free:
            twist = TwistStamped()
            twist.header.stamp, twist.header.frame_id = time_msg, self.frame_id
            free = state['root_velocity'][self._free[0]:self._free[0] + 6]
            linear, angular = twist.twist.linear, twist.twist.angular
            linear.x, linear.y, linear.z, angular.x, angular.y, angular.z = map(float, free)
            out.append((_TWIST, twist))
        return out

    def state(self, by_topic):
        """
        Rebuild the observation's inputs from received messages ({topic name: message}).

        Returns a dict like ``robot_state()`` with what ``observation_from_state`` reads; joint
        values are taken by name, so any JointState order works.
        """
        joints = by_topic['joint_states']
        index = {name: i for i, name in enumerate(joints.name)}
        order = [index[name] for name in self.joint_names]
        position = np.asarray(joints.position)[order]
        velocity = np.asarray(joints.velocity)[order]
        actuated = len(self.joint_names) - len(self._roots)
        state = {'joint_position': position[:actuated], 'joint_velocity': velocity[:actuated]}
        if 'puck_pose' in by_topic:
            p, q = by_topic['puck_pose'].pose.position, by_topic['puck_pose'].pose.orientation
            g = by_topic['goal_point'].point
            state['object_pose'] = (np.array([p.x, p.y, p.z]), np.array([q.w, q.x, q.y, q.z]))
            state['goal_position'] = np.array([g.x, g.y, g.z])
            return state
        size = len(self._roots) + (7 if self._free else 0)
        root_position, root_velocity = np.zeros(size), np.zeros(size - (1 if self._free else 0))
        root_position[self._roots] = position[actuated:]
        root_velocity[self._roots] = velocity[actuated:]
        if self._free:
            p, q = by_topic['base_pose'].pose.position, by_topic['base_pose'].pose.orientation
            twist = by_topic['base_twist'].twist
            linear, angular = twist.linear, twist.angular
            start = self._free[0]
            root_position[start:start + 7] = [p.x, p.y, p.z, q.w, q.x, q.y, q.z]
            root_velocity[start:start + 6] = [linear.x, linear.y, linear.z,
                                              angular.x, angular.y, angular.z]
        state['root_position'], state['root_velocity'] = root_position, root_velocity
        return state


def command_message(physical, label):
    """Return a Float64MultiArray command with one layout dimension labelled ``label``."""
    msg = Float64MultiArray()
    size = len(physical)
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=size)]
    msg.data = doubles(physical)
    return msg


def command_values(msg):
    """Return (values as float64 numpy, first layout dimension label or '') of a command."""
    label = msg.layout.dim[0].label if msg.layout.dim else ''
    return np.frombuffer(msg.data, dtype=np.float64), label


def event_message(fields):
    """Return the episode_event String for a dict of event fields."""
    return String(data=json.dumps(fields))


def diagnostics_message(ns, name, level, text, values):
    """Return a DiagnosticArray with one status (values: {key: value}, shown with str())."""
    status = DiagnosticStatus(level=level, name=name, message=text, hardware_id='mujoco')
    status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
    array_msg = DiagnosticArray(status=[status])
    array_msg.header.stamp = stamp(ns)
    return array_msg


_INFINITE = QosTime(9223372036, 854775807)  # rmw's RMW_DURATION_INFINITE, as Jazzy bags hold it


def _duration(duration):
    sec, nsec = divmod(duration.nanoseconds, SECOND)
    return _INFINITE if duration.nanoseconds in (0, 9223372036854775807) else QosTime(sec, nsec)


def recorded_qos(profile):
    """
    Return the offered QoS that ``ros2 bag record`` (Jazzy) stores for a publisher of ``profile``.

    Graph discovery reports history UNKNOWN with depth 0, unset durations as infinite and the
    default liveliness as AUTOMATIC; a live recording stores exactly that.
    """
    liveliness = profile.liveliness.value or 1  # SYSTEM_DEFAULT (0) resolves to AUTOMATIC
    return [Qos(history=QosHistory.UNKNOWN, depth=0,
                reliability=QosReliability(profile.reliability.value),
                durability=QosDurability(profile.durability.value),
                deadline=_duration(profile.deadline), lifespan=_duration(profile.lifespan),
                liveliness=QosLiveliness(liveliness),
                liveliness_lease_duration=_duration(profile.liveliness_lease_duration),
                avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))]
