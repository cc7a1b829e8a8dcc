"""
A policy node that waits on purpose is not stale: first weights late, pacing, over real DDS.

Observation trigger: a stale spell is the node having answered the newest observation and no
new one coming for stale_observation_timeout_s. An observation that waited longer than that for
its answer (the first weights came late: BC pretraining; or the learner paced the robot) is no
spell, and the next observation must get a computed command, not the safe behaviour. Seen in
the node suite: every run whose BC took longer than the timeout started with a stale spell and
lost the first transitions of its first episode.
"""

import json
import time

from csil_ros.core.config import PolicyConfig
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_to_bytes
from csil_ros.nodes.messages import (bytes_message, LATCHED_QOS, LEARNER_STATUS_TOPIC,
                                     STATUS_QOS, WEIGHTS_TOPIC)
from domains import domain_id
from geometry_msgs.msg import PointStamped, PoseStamped
import numpy as np
import pytest
from ros_clients import NodeProcess, ros_parameters, RosClient
from sensor_msgs.msg import JointState
from sim_bridge.messages import QOS, stamp
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
import torch

DOMAIN_ID = domain_id('policy_waits')
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'OMP_NUM_THREADS': '1'}
STALE_S = 1.5  # s: well above a stall of this process under load (CI)
WAIT_S = STALE_S + 1.0  # how long an observation waits for its answer on purpose
STATUS = 'policy: robot 0'


class Robot(RosClient):
    """Plays a push robot and the learner: observations, weights, status out; commands in."""

    def __init__(self):
        """Create the client node in its own context on this module's domain."""
        super().__init__('waiting_robot', ROS_ENV)
        node = self.node
        self.topics = [node.create_publisher(kind, name, QOS) for kind, name in (
            (JointState, 'joint_states'), (PoseStamped, 'puck_pose'),
            (PointStamped, 'goal_point'))]
        self.commands = []
        node.create_subscription(Float64MultiArray, 'command',
                                 lambda msg: self.commands.append(bytes(msg.data)), QOS)
        self.keep_diagnostics()
        self.weights = node.create_publisher(UInt8MultiArray, WEIGHTS_TOPIC, LATCHED_QOS)
        self.status = node.create_publisher(String, LEARNER_STATUS_TOPIC, STATUS_QOS)
        self.stamp, self.rng = time.time_ns(), np.random.default_rng(0)

    def observe(self):
        """Publish one step's observation topics with a new stamp."""
        self.stamp += 50_000_000
        joints = JointState(name=['shoulder_joint', 'elbow_joint', 'wrist_joint'],
                            position=self.rng.uniform(-1, 1, 3).tolist(),
                            velocity=self.rng.uniform(-1, 1, 3).tolist(), effort=[0.0] * 3)
        puck, goal = PoseStamped(), PointStamped()
        puck.pose.position.x, puck.pose.orientation.w = 0.38, 1.0
        goal.point.x, goal.point.y = 0.45, 0.05
        for publisher, msg in zip(self.topics, (joints, puck, goal)):
            msg.header.stamp = stamp(self.stamp)
            publisher.publish(msg)

    def allow(self, accept_until):
        """Publish a learner status that lets the node collect up to accept_until steps."""
        self.status.publish(String(data=json.dumps({'phase': 'finetune',
                                                    'accept_until': accept_until})))

    def answers(self, count, timeout=10.0):
        """Wait until `count` commands arrived; return them."""
        assert self.spin_until(lambda: len(self.commands) >= count, timeout), self.commands
        return self.commands

    def fresh_status(self, timeout=10.0):
        """Return the node's next /diagnostics values."""
        self.diagnostics.pop(STATUS, None)
        assert self.spin_until(lambda: STATUS in self.diagnostics, timeout), 'no diagnostics'
        return self.diagnostics[STATUS]


@pytest.fixture()
def robot():
    """Start a paced policy node (observation trigger) without weights; SIGINT it at the end."""
    process = NodeProcess('csil_ros.nodes.policy_node', ros_parameters(
        'contract:=push', f'stale_observation_timeout_s:={STALE_S}', 'pace_to_learner:=true',
        'diagnostics_period_s:=0.2'), ROS_ENV)
    client = Robot()
    try:
        client.fresh_status(timeout=60.0)
        # A one-off observation must not go out before the node's readers matched this
        # client's writers (matching is not symmetric): wait for ours, then a moment more.
        assert client.spin_until(lambda: all(p.get_subscription_count() for p in client.topics),
                                 30.0), 'the node never subscribed'
        client.spin_for(1.0)
        yield client
    finally:
        client.close()
        code, output = process.stop(), process.output()
        assert code == 0 and 'Traceback' not in output, f'exited {code}:\n{output}'


def _next_is_computed(robot, count):
    """Answer the next observation at once: a policy command (not the hold), no spell."""
    time.sleep(STALE_S / 5)
    robot.observe()
    commands = robot.answers(count + 1)
    assert len(commands) == count + 1
    assert commands[-1] != commands[-2]  # sampled by the policy; the hold repeats the bytes
    values = robot.fresh_status()
    assert values['stale_spells'] == '0', values
    assert values['interrupted_transitions'] == '0', values
    assert values['safe_commands'] == '0', values


def test_waiting_for_weights_or_the_learner_is_no_stale_spell(robot):
    """An observation answered late on purpose, twice: the next ones get computed commands."""
    torch.manual_seed(0)
    robot.observe()
    for _ in range(4):  # the status again and again: it is not latched
        robot.allow(1000)
        assert not robot.spin_until(lambda: robot.commands, WAIT_S / 4)  # no weights yet
    robot.weights.publish(bytes_message(policy_to_bytes(build_policy(16, 3, PolicyConfig()),
                                                        1, 0)))
    robot.answers(1)
    _next_is_computed(robot, 1)
    robot.allow(0)  # paced from now on, once the node has taken it:
    assert robot.spin_until(lambda: str(robot.diagnostics.get(STATUS, {}).get(
        'accept_until')) in ('0', '0.0'), 10.0), robot.diagnostics.get(STATUS)
    robot.observe()
    assert not robot.spin_until(lambda: len(robot.commands) > 2, WAIT_S)
    robot.allow(1000)
    robot.answers(3)
    _next_is_computed(robot, 3)
