"""
The plumbing of the DDS tests: a plain rclpy client node and node processes on a test domain.

Each test module passes its own ROS_ENV (a ROS_DOMAIN_ID apart from the other modules' and
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), so parallel runs and other robots on the network never
meet its nodes. The test modules keep their own publishers and subscriptions in subclasses.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

from diagnostic_msgs.msg import DiagnosticArray
import rclpy
from rclpy.executors import SingleThreadedExecutor

REPO = Path(__file__).resolve().parents[1]
DRAIN_CALLBACKS = 200  # at most this many queued callbacks are run after a deadline
STACK_DUMP_WAIT_S = 1.0  # a process that outlived its stop has this long to print its stacks


def status_values(status):
    """Return a DiagnosticStatus's values as {key: value}."""
    return {kv.key: kv.value for kv in status.values}


def ros_parameters(*parameters):
    """Return the ``-p name:=value`` arguments of ``parameters``."""
    return [item for parameter in parameters for item in ('-p', parameter)]


class RosClient:
    """A plain rclpy node in its own context on the domain of ``ros_env``, with an executor."""

    spin_timeout = 10.0  # seconds spin_until waits when the caller names no timeout

    def __init__(self, name, ros_env):
        """Create the node ``name``; close() restores the environment ros_env changed."""
        self._saved = {key: os.environ.get(key) for key in ros_env}
        os.environ.update(ros_env)  # read by the middleware when the context starts
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(ros_env['ROS_DOMAIN_ID']))
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def keep_diagnostics(self, topic='/diagnostics', qos=50):
        """Keep diagnostic_entry() of the newest status of each name in ``self.diagnostics``."""
        self.diagnostics = {}
        self.node.create_subscription(DiagnosticArray, topic, self._on_diagnostics, qos)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            self.diagnostics[status.name] = self.diagnostic_entry(status)

    def diagnostic_entry(self, status):
        """Return what keep_diagnostics() keeps of a status: its values."""
        return status_values(status)

    def spin_until(self, predicate, timeout=None):
        """Process callbacks until ``predicate()`` holds; return False on timeout."""
        deadline = time.monotonic() + (self.spin_timeout if timeout is None else timeout)
        while not predicate():
            if time.monotonic() > deadline:
                # A stall of this process may have eaten the window: what already arrived
                # is processed before the answer is no.
                for _ in range(DRAIN_CALLBACKS):
                    self.executor.spin_once(timeout_sec=0)
                    if predicate():
                        return True
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def spin_for(self, seconds):
        """Process callbacks for ``seconds``."""
        self.spin_until(lambda: False, timeout=seconds)

    def close(self):
        """Destroy the node, shut its context down and restore the environment."""
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        for key, value in self._saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


class NodeProcess:
    """``python -m <module> --ros-args <arguments>`` on ros_env's domain, output to a file."""

    def __init__(self, module, arguments, ros_env):
        """Start the process."""
        self.log = tempfile.TemporaryFile(mode='w+')
        self.process = subprocess.Popen(
            [sys.executable, '-m', module, '--ros-args', *arguments], cwd=REPO,
            env={**os.environ, **ros_env}, stdout=self.log, stderr=subprocess.STDOUT)

    def output(self):
        """Return what the process printed so far."""
        self.log.seek(0)
        return self.log.read()

    def interrupt(self, sig=signal.SIGINT):
        """Send ``sig`` unless the process has exited."""
        if self.process.poll() is None:
            self.process.send_signal(sig)

    def wait(self, timeout=15.0):
        """Wait for the exit (kill after ``timeout``); return the exit code, None if killed."""
        try:
            return self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            # Every node dumps its threads' stacks on SIGUSR1 (startup.py): the output then
            # says where a node that ignored its stop was.
            self.process.send_signal(signal.SIGUSR1)
            time.sleep(STACK_DUMP_WAIT_S)
            self.process.kill()
            self.process.wait(timeout=10.0)
            return None

    def stop(self, sig=signal.SIGINT, timeout=15.0):
        """Send ``sig`` and wait for the exit (kill after ``timeout``); return wait()'s code."""
        self.interrupt(sig)
        return self.wait(timeout)


def stop_all(processes, timeout=15.0):
    """SIGINT every NodeProcess of {name: process} at once, then wait; return {name: code}."""
    for process in processes.values():  # all at once: each takes a moment to exit
        process.interrupt()
    return {name: process.wait(timeout) for name, process in processes.items()}
