"""
A node whose constructor raises is destroyed before the error goes on; SIGUSR1 dumps stacks.

A take that fails while the shutdown is on its way is a clean stop; one that is not, raises.

csil_ros/nodes/startup.py: a refused start must not leave its half-made node to the garbage
collector after rclpy's shutdown (test_security.py starts two refused learners).
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

from csil_ros.nodes.startup import construct, spin_until_shutdown
from domains import domain_id
import pytest
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String
import yaml

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = domain_id('node_startup')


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


def failing_take():
    """Raise what rclpy raised in CI when a message take lost the race with the shutdown."""
    raise RuntimeError("Unable to convert call argument '0' to Python object")


def test_a_failed_take_that_the_shutdown_follows_is_a_clean_stop(context):
    threading.Timer(0.2, context.shutdown).start()  # the signal handler's thread, late
    spin_until_shutdown(failing_take, context=context, grace_s=10.0)
    assert not context.ok()


def test_a_failed_take_while_running_on_is_raised(context):
    started = time.monotonic()
    with pytest.raises(RuntimeError, match='Unable to convert'):
        spin_until_shutdown(failing_take, context=context, grace_s=0.3)
    assert context.ok() and time.monotonic() - started >= 0.3


def test_a_signal_during_the_spin_ends_it_quietly(context):
    def interrupted():
        raise KeyboardInterrupt

    spin_until_shutdown(interrupted, context=context)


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
