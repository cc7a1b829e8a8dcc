"""
The bridge node as a separate process, and a plain rclpy client (no project code) to drive it.

Both run on this test run's own ROS domain (domains.py) with discovery limited to the
host, so parallel runs and other robots on the network never meet them.
"""

import contextlib
import json
from pathlib import Path
import signal
import time

from diagnostic_msgs.msg import DiagnosticArray
from domains import domain_id
from geometry_msgs.msg import PointStamped, PoseStamped
from rclpy.qos import QoSProfile
from ros_clients import NodeProcess, ros_parameters, RosClient, status_values
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import Trigger

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = domain_id('bridge')
SETTLE_S = 0.3  # s: a reset takes in what was already sent before it returns
ROS_ENV = {'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def stamp_ns(msg):
    """Return a message's header stamp in nanoseconds."""
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class BridgeProcess(NodeProcess):
    """`python -m sim_bridge.node` with the given -p parameters, output to a temporary file."""

    config = REPO / 'config' / 'sim_bridge.yaml'  # the defaults, as a user would pass them

    def __init__(self, *parameters, ros_env=ROS_ENV):
        """Start the node on the test domain (or ``ros_env``'s); push unless ``task:=`` says."""
        if not any(parameter.startswith('task:=') for parameter in parameters):
            # The clients here check push's puck and 16-d observation; the default is reach.
            parameters = ('task:=push', *parameters)
        super().__init__('sim_bridge.node', ['--params-file', str(self.config),
                                             *ros_parameters(*parameters)], ros_env)

    def stop(self, sig=signal.SIGINT, timeout=15.0):
        """Send ``sig``, wait for the exit (kill after ``timeout``); return (code, output)."""
        return super().stop(sig, timeout), self.output()


class Client(RosClient):
    """A plain rclpy node in its own context: records what the bridge publishes."""

    def __init__(self):
        """Create the node, its subscriptions, command publisher and reset client."""
        super().__init__('bridge_test_client', ROS_ENV)
        qos = QoSProfile(depth=200)  # reliable, volatile: every message, nothing stale
        self.joints, self.events, self.pucks, self.goals, self.diagnostics = [], [], [], [], []
        node = self.node
        node.create_subscription(JointState, 'joint_states', self.joints.append, qos)
        node.create_subscription(PoseStamped, 'puck_pose', self.pucks.append, qos)
        node.create_subscription(PointStamped, 'goal_point', self.goals.append, qos)
        node.create_subscription(String, 'episode_event',
                                 lambda msg: self.events.append(json.loads(msg.data)), qos)
        node.create_subscription(
            DiagnosticArray, '/diagnostics', lambda msg: self.diagnostics.append(
                (time.monotonic(), status_values(msg.status[0]), msg.status[0].level,
                 stamp_ns(msg) / 1e9)), qos)  # arrival here; the bridge's stamp
        self.command = node.create_publisher(Float64MultiArray, 'command', qos)
        self.reset_client = node.create_client(Trigger, 'reset')

    def connect(self, timeout=30.0):
        """Wait until the bridge and this client see each other and an observation arrived."""
        assert self.spin_until(
            lambda: self.command.get_subscription_count() > 0 and self.joints
            and self.reset_client.service_is_ready(), timeout), 'the bridge never showed up'

    def send(self, values, label=None):
        """Publish a command, with a one-dimension layout when ``label`` is given."""
        msg = Float64MultiArray(data=[float(v) for v in values])
        if label is not None:
            msg.layout.dim = [MultiArrayDimension(label=label, size=len(values),
                                                  stride=len(values))]
        self.command.publish(msg)

    def latest_stamp(self):
        """Return the stamp of the newest joint state (-1 before any)."""
        return stamp_ns(self.joints[-1]) if self.joints else -1

    def step(self, values, label=None, timeout=10.0, moves=True):
        """
        Send one command and return the joint state that answers it.

        `moves`: the command steps the robot, so the answer is stamped later than every joint
        state so far (a republished first observation that arrives first is not the answer).
        False: any next joint state answers (a refused command gets the unchanged one).
        """
        count, latest = len(self.joints), self.latest_stamp()
        self.send(values, label)
        answered = ((lambda: self.latest_stamp() > latest) if moves
                    else (lambda: len(self.joints) > count))
        assert self.spin_until(answered, timeout), 'no answer'
        return self.joints[-1]

    def reset(self):
        """Call the reset service; return the response once the new episode has started."""
        latest = self.latest_stamp()
        future = self.reset_client.call_async(Trigger.Request())
        assert self.spin_until(future.done), 'reset did not answer'
        # The start event of the episode the answer names ('episode N started', node.py), not
        # any new one: the bridge's first start event can still be on its way when a test
        # begins, and arrived after the reset under load (CI at d5afd35).
        episode = int(future.result().message.split()[1])
        # The start event and the first observation travel on different topics (the reset
        # takes a control period, so the first observation is stamped later than any before).
        assert self.spin_until(lambda: {'event': 'start', 'episode': episode} in self.events
                               and self.latest_stamp() > latest), 'no new episode'
        # Observations sent before the reset and not yet taken in would otherwise come after
        # the first one of the new episode; a lockstep bridge sends nothing new meanwhile.
        self.spin_for(SETTLE_S)
        return future.result()

    def fresh_diagnostics(self, timeout=5.0):
        """Return the values of the first /diagnostics status the bridge stamped from now on."""
        # The bridge's stamp, not the arrival: a status sent before a command and taken after
        # its answer holds the counts from before the command (same host, same clock).
        since = time.time()
        assert self.spin_until(lambda: self.diagnostics and self.diagnostics[-1][3] > since,
                               timeout), 'no /diagnostics'
        return self.diagnostics[-1][1]


@contextlib.contextmanager
def running_bridge(stop_signal, *parameters):
    """
    Yield a connected Client to a bridge process started with ``parameters``.

    Afterwards the bridge is stopped with ``stop_signal`` and must exit 0, without a traceback,
    leaving no process behind.
    """
    process = BridgeProcess(*parameters)
    client = Client()
    try:
        client.connect()
        yield client
    finally:
        client.close()
        code, output = process.stop(stop_signal)
        name = signal.Signals(stop_signal).name
        assert code == 0, f'the bridge exited with {code} after {name}:\n{output}'
        assert 'Traceback' not in output, output
        assert process.process.poll() is not None
