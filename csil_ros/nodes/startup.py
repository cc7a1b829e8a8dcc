"""
What every node's main() does around its node's constructor (learner, policy, replay, bridge).

A constructor that raises (a refused file, a bad parameter) after rclpy made the node leaves a
half-made node: its publishers, services and rcl node would be torn down by the garbage
collector after main()'s rclpy.try_shutdown(), in no set order. rclpy's own destroy_node()
destroys a node's entities first and in order "to work around a possible hang" (its comment;
ros2/rclpy#456, ros2/launch#124 destroy nodes before shutdown for the same reason).
`construct` does that before the error goes on, so a refused start exits with its message at
once, in the order a clean stop uses.

`dump_stacks_on_sigusr1`: `kill -USR1 <pid>` prints every thread's Python stack to stderr and
the node runs on, for a node that seems stuck.

`StopSignals` and `spin_until_stopped`: every node's SIGINT and SIGTERM, from main()'s start,
with rclpy's own handlers left out (`rclpy.init(signal_handler_options=NO)`), for two faults
seen here. Under rclpy's, SIGINT raises KeyboardInterrupt at whatever bytecode runs next, also
inside rclpy's executor: it surfaced as a RuntimeError from a message's conversion (CI stop 15)
and as a half-made Task's "Exception ignored" traceback at a policy node's stop (1 in 4 runs of
test_policy_node.py here, with a training run beside it; CI stop 27 saw a bridge not stop).
And a node started with SIGINT ignored (a background job of a non-interactive shell: `cmd &`,
nohup) has no Python SIGINT handler: a SIGINT during its start was lost and the node ran on (9
of 38 bridges signalled 3-8 s after their start; each signal came 0.3-1.9 s before the end of
its start), or, just after rclpy.init, ended it with a traceback (test_node_startup.py has it).
Here a signal during the start raises KeyboardInterrupt, as Python's default does, and main()
exits 0; a signal while spinning only sets the flag, and the spin returns within SPIN_PERIOD_S.
"""

import faulthandler
import signal
import sys
from typing import Callable, Optional

from rclpy.executors import Executor, ExternalShutdownException
from rclpy.node import Node

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# The longest a spin waits before it checks the flag: without rclpy's handlers nothing wakes
# the wait set on a signal. 0.1 s as the learner has always used; a stop needs no less.
SPIN_PERIOD_S = 0.1


def dump_stacks_on_sigusr1() -> None:
    """Print every thread's Python stack to stderr on SIGUSR1 (faulthandler; no Python runs)."""
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)


class StopSignals:
    """SIGINT and SIGTERM handlers: KeyboardInterrupt during the start, a flag once spinning."""

    def __init__(self):
        """Install the handlers (over an inherited SIG_IGN too: ros2 launch stops with SIGINT)."""
        self.received = None  # the number of the first signal, None until one arrives
        self.started = False  # set by construct once the node is made: a signal raises nothing
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._handle)

    def __bool__(self) -> bool:
        return self.received is not None

    def _handle(self, signum, frame):
        if self.received is None:
            self.received = signum
        if not self.started:
            raise KeyboardInterrupt  # the start stops where it is; main() exits 0

    def ignore(self) -> None:
        """Ignore both signals from now on: what follows (closing a store) must not be cut."""
        for signum in STOP_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)


def spin_until_stopped(executor: Executor, stop: StopSignals,
                       done: Callable[[], bool] = lambda: False) -> None:
    """Spin `executor` until a stop signal, done(), or a shutdown of its context."""
    try:
        while not stop and not done() and executor.context.ok():
            executor.spin_once(timeout_sec=SPIN_PERIOD_S)
    except ExternalShutdownException:  # rclpy.try_shutdown() from elsewhere: a clean stop
        pass


def construct(node_class, stop: Optional[StopSignals] = None, **kwargs) -> Node:
    """Return node_class(**kwargs); if it raises, destroy what rclpy made for it, then raise."""
    node = node_class.__new__(node_class)
    try:
        node.__init__(**kwargs)
        if stop is not None:  # still inside the try: a signal up to here is a destroyed start
            stop.started = True
    except BaseException:
        if hasattr(node, 'handle'):  # rclpy made the rcl node
            _destroy(node)
        raise
    return node


def _destroy(node: Node) -> None:
    """Destroy the rclpy entities and the rcl node of a node whose constructor raised."""
    # rclpy's own destroy_node: the subclass's override may need what its constructor did
    # not get to make (the policy node's parsing thread, the replay node's store).
    try:
        Node.destroy_node(node)
    except AttributeError:
        # rclpy's constructor itself stopped (a use_sim_time override of the wrong type)
        # before its type description service: its entities are destroyed, the node is not.
        node.handle.destroy_when_not_in_use()
