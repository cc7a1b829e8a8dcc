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

`spin_until_shutdown`: runs a node's spin until SIGINT, SIGTERM or an external shutdown, and
counts a message take that fails in the race with that shutdown as the clean stop it is.
"""

import faulthandler
import signal
import sys
import time
from typing import Callable, Optional

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

# How long a failed take waits for the shutdown it may be racing. rclpy's signal handler wakes
# the executor before it shuts the context down, on its own thread: CI saw the policy node's
# take fail with rclpy.ok() still True (stop 15). Milliseconds suffice; a real fault waits this.
SHUTDOWN_GRACE_S = 2.0


def dump_stacks_on_sigusr1() -> None:
    """Print every thread's Python stack to stderr on SIGUSR1 (faulthandler; no Python runs)."""
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)


def spin_until_shutdown(spin: Callable[[], None], context: Optional[Context] = None,
                        grace_s: float = SHUTDOWN_GRACE_S) -> None:
    """Run spin() to its end by a signal or shutdown; re-raise a fault that is neither."""
    try:
        spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # rclpy can take a message after the shutdown signal and fail converting it (seen under
        # load here, and ros/joint_state_publisher#117): a clean stop, unless still running.
        if not _shut_down_within(grace_s, context):
            raise


def _shut_down_within(timeout_s: float, context: Optional[Context]) -> bool:
    """Whether the context is (or within timeout_s becomes) shut down."""
    deadline = time.monotonic() + timeout_s
    try:
        while rclpy.ok(context=context):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
    except KeyboardInterrupt:  # the signal itself, arriving while we wait for its shutdown
        pass
    return True


def construct(node_class, **kwargs) -> Node:
    """Return node_class(**kwargs); if it raises, destroy what rclpy made for it, then raise."""
    node = node_class.__new__(node_class)
    try:
        node.__init__(**kwargs)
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
