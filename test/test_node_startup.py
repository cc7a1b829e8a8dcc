"""
A node whose constructor raises is destroyed before the error goes on; SIGUSR1 dumps stacks.

csil_ros/nodes/startup.py: a refused start must not leave its half-made node to the garbage
collector after rclpy's shutdown (test_security.py starts two refused learners).
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from csil_ros.nodes.startup import construct
import pytest
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String
import yaml

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 15 + os.getpid() % 5  # apart from the other node tests' domains


class Refusing(Node):
    """Raises after making a publisher, as a node refusing a file does; remembers itself."""

    made = []

    def __init__(self, **kwargs):
        """Make the node and a publisher, then refuse."""
        Refusing.made.append(self)
        super().__init__('refusing', **kwargs)
        self.create_publisher(String, 'refusing/out', 1)
        raise ValueError('refused')


@pytest.fixture
def context():
    """Return an rclpy context of its own; shut down after the test."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    yield context
    rclpy.try_shutdown(context=context)


@pytest.mark.parametrize('overrides', [[], [Parameter('use_sim_time', value='yes')]],
                         ids=['the subclass refuses', "rclpy's own constructor refuses"])
def test_a_refused_node_is_destroyed_before_the_error_goes_on(context, overrides):
    with pytest.raises(Exception, match='refused|expecting type'):
        construct(Refusing, context=context, parameter_overrides=overrides)
    node = Refusing.made[-1]
    assert list(node.publishers) == [] and list(node.services) == []
    with pytest.raises(Exception, match='destruction was requested'):
        node.get_name()


def test_a_node_that_constructs_is_returned_alive(context):
    node = construct(Node, node_name='fine', context=context)
    assert node.get_name() == 'fine'
    node.destroy_node()


def test_sigusr1_prints_every_thread_stack_and_the_node_runs_on(tmp_path):
    params = tmp_path / 'learner.yaml'
    params.write_text(yaml.safe_dump({'learner': {'ros__parameters': {
        'run_dir': str(tmp_path / 'run'), 'torch_threads': 1}}}))
    log = tmp_path / 'learner.log'
    with open(log, 'w') as out:
        process = subprocess.Popen(
            [sys.executable, '-m', 'csil_ros.nodes.learner_node', '--ros-args',
             '--params-file', str(params)], cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
            env={**os.environ, 'ROS_DOMAIN_ID': str(DOMAIN_ID),
                 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'OMP_NUM_THREADS': '1'})
    try:
        deadline = time.monotonic() + 120.0
        while 'waiting for' not in log.read_text() and time.monotonic() < deadline:
            assert process.poll() is None, log.read_text()
            time.sleep(0.2)
        process.send_signal(signal.SIGUSR1)
        while 'most recent call first' not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert process.poll() is None, log.read_text()  # the dump did not end it
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 0, log.read_text()
    finally:
        process.kill()
        process.wait()
    text = log.read_text()
    assert 'Current thread' in text and 'learner_node.py' in text, text
