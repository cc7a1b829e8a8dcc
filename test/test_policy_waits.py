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
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

from csil_ros.core.config import PolicyConfig
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_to_bytes
from csil_ros.nodes.messages import (bytes_message, LATCHED_QOS, LEARNER_STATUS_TOPIC,
                                     STATUS_QOS, WEIGHTS_TOPIC)
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseStamped
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from sim_bridge.messages import QOS, stamp
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
import torch

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 90 + os.getpid() % 10  # apart from the other node tests' domains
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'OMP_NUM_THREADS': '1'}
STALE_S = 0.5
WAIT_S = 4 * STALE_S  # how long an observation waits for its answer on purpose
STATUS = 'policy: robot 0'


class Robot:
    """Plays a push robot and the learner: observations, weights, status out; commands in."""

    def __init__(self):
        """Create the client node in its own context on this module's domain."""
        os.environ.update(ROS_ENV)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=DOMAIN_ID)
        node = self.node = rclpy.create_node('waiting_robot', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        self.topics = [node.create_publisher(kind, name, QOS) for kind, name in (
            (JointState, 'joint_states'), (PoseStamped, 'puck_pose'),
            (PointStamped, 'goal_point'))]
        self.commands, self.diagnostics = [], {}
        node.create_subscription(Float64MultiArray, 'command',
                                 lambda msg: self.commands.append(bytes(msg.data)), QOS)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 50)
        self.weights = node.create_publisher(UInt8MultiArray, WEIGHTS_TOPIC, LATCHED_QOS)
        self.status = node.create_publisher(String, LEARNER_STATUS_TOPIC, STATUS_QOS)
        self.stamp, self.rng = time.time_ns(), np.random.default_rng(0)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    def spin_until(self, predicate, timeout):
        """Process callbacks until ``predicate()`` holds; return whether it did."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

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

    def close(self):
        """Destroy the node and shut its context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture()
def robot():
    """Start a paced policy node (observation trigger) without weights; SIGINT it at the end."""
    log = tempfile.TemporaryFile(mode='w+')
    process = subprocess.Popen(
        [sys.executable, '-m', 'csil_ros.nodes.policy_node', '--ros-args', '-p',
         f'stale_observation_timeout_s:={STALE_S}', '-p', 'pace_to_learner:=true', '-p',
         'diagnostics_period_s:=0.2'],
        cwd=REPO, env={**os.environ, **ROS_ENV}, stdout=log, stderr=subprocess.STDOUT)
    client = Robot()
    try:
        client.fresh_status(timeout=60.0)
        yield client
    finally:
        client.close()
        process.send_signal(signal.SIGINT)
        try:
            code = process.wait(timeout=15.0)
        except subprocess.TimeoutExpired:
            process.kill()
            code = process.wait(timeout=10.0)
        log.seek(0)
        output = log.read()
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
    robot.allow(int(robot.fresh_status()['collected_steps']))  # paced from now on
    robot.observe()
    assert not robot.spin_until(lambda: len(robot.commands) > 2, WAIT_S)
    robot.allow(1000)
    robot.answers(3)
    _next_is_computed(robot, 3)
