"""
A node whose constructor raises is destroyed before the error goes on; SIGUSR1 dumps stacks.

SIGINT and SIGTERM (StopSignals): during the start they stop it and destroy the half-made
node; while spinning they end the spin and raise nothing; a node started with SIGINT ignored,
as a background job of a shell is, still stops on a SIGINT during its start.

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

from csil_ros.nodes.startup import construct, spin_until_stopped, STOP_SIGNALS, StopSignals
from domains import domain_id
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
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


class SignalledInStart(Node):
    """Sends itself SIGINT halfway through its constructor, as a Ctrl-C during a start does."""

    made = []

    def __init__(self, **kwargs):
        """Make the node and a publisher, signal, then wait for the handler to act."""
        SignalledInStart.made.append(self)
        super().__init__('signalled', **kwargs)
        self.create_publisher(String, 'signalled/out', 1)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(10.0)  # the handler runs in the sleep; its KeyboardInterrupt ends it at once
        self.finished = True


@pytest.fixture
def stop():
    """Return StopSignals installed in this process; pytest's own handlers are put back after."""
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    yield StopSignals()
    for signum, handler in previous.items():
        signal.signal(signum, handler)


def test_a_signal_during_the_start_stops_it_and_destroys_the_half_made_node(context, stop):
    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        construct(SignalledInStart, stop, context=context)
    node = SignalledInStart.made[-1]
    assert time.monotonic() - started < 5.0 and not hasattr(node, 'finished')
    assert stop.received == signal.SIGINT and not stop.started
    assert list(node.publishers) == []


def test_a_signal_while_spinning_ends_the_spin_and_raises_nothing(context, stop):
    node = construct(Node, stop, node_name='spinning', context=context)
    assert stop.started and not stop
    ticks = []

    def tick():
        ticks.append(time.monotonic())
        if len(ticks) == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    node.create_timer(0.05, tick)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spin_until_stopped(executor, stop)
    assert stop.received == signal.SIGTERM and len(ticks) == 3
    assert time.monotonic() - ticks[-1] < 2.0  # within a spin period, not at a timeout
    executor.shutdown()
    node.destroy_node()


def test_a_spin_ends_when_done_or_when_its_context_is_shut_down(context, stop):
    node = construct(Node, stop, node_name='ending', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    calls = []
    spin_until_stopped(executor, stop, done=lambda: calls.append(1) or len(calls) > 3)
    assert len(calls) == 4 and not stop
    threading.Timer(0.3, context.try_shutdown).start()
    spin_until_stopped(executor, stop)
    assert not context.ok() and not stop
    executor.shutdown()
    node.destroy_node()


def sigint_caught(pid):
    """Whether process ``pid`` has a handler for SIGINT (its /proc status, SigCgt bit 2)."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('SigCgt:'):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
    return False


@pytest.mark.skipif(not Path('/proc/self/status').is_file(), reason='needs /proc (Linux)')
def test_a_bridge_started_with_sigint_ignored_stops_on_a_sigint_in_its_start(tmp_path):
    # A background job of a non-interactive shell (`cmd &`, nohup, CI) inherits SIGINT
    # ignored, and Python then installs no handler of its own.
    with open(tmp_path / 'bridge.log', 'w') as out:
        process = subprocess.Popen(
            [sys.executable, '-m', 'sim_bridge.node', '--ros-args', '-p', 'mode:=realtime'],
            cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
            env={**os.environ, 'ROS_DOMAIN_ID': str(DOMAIN_ID),
                 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'OMP_NUM_THREADS': '1'})
    try:
        deadline = time.monotonic() + 120.0
        while not sigint_caught(process.pid):  # main() has begun: its start is under way
            assert process.poll() is None and time.monotonic() < deadline, \
                (tmp_path / 'bridge.log').read_text()
            time.sleep(0.005)
        process.send_signal(signal.SIGINT)
        code = process.wait(timeout=30)
    finally:
        process.kill()
        process.wait()
    output = (tmp_path / 'bridge.log').read_text()
    assert code == 0 and 'Traceback' not in output, output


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
