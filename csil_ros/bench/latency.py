"""
`csil-ros bench latency`: the policy node's observation-to-command latency under weight swaps.

The benchmark plays the robot: a thread publishes the push contract's observation topics (one
joint state, puck pose and goal point per tick, one shared stamp) at 100 Hz and then 500 Hz,
while new weights (the same HetStat architecture, a new version each time) arrive every
second. The real policy node runs as its own process on a private ROS domain, acting on every
observation (trigger 'observation').

* latency: receipt time of each command minus the publish time of the newest observation
  before it (exact while the node answers every tick within a period; a node that falls
  behind shows as missed ticks);
* missed_ticks: observations that got no command before the next observation was published;
* swap latency: from publishing version v to receiving the first transition computed with v
  (an upper bound: a transition is published when the next observation arrives, so it adds
  up to one period and one transport hop).
"""

import argparse
import json
import os
import tempfile
import threading
import time

from csil_ros.core.config import PolicyConfig
from csil_ros.core.policies import build_policy
from csil_ros.core.serialization import policy_to_bytes
from csil_ros.experiment.processes import NodeSpec, ProcessGroup
from csil_ros.nodes.messages import (bytes_message, LATCHED_QOS, rows_from_message, split_rows,
                                     STREAM_QOS, TRANSITIONS_TOPIC, WEIGHTS_TOPIC)
from geometry_msgs.msg import PointStamped, PoseStamped
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from sim_bridge.messages import QOS, stamp
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
import torch

JOINTS = ['shoulder_joint', 'elbow_joint', 'wrist_joint']
OBS_DIM, ACTION_DIM = 16, 3


class RobotStandIn:
    """Publishes observations at a rate, records commands and transitions with receipt times."""

    def __init__(self, context):
        """Create the node, publishers and subscriptions."""
        self.node = rclpy.create_node('latency_bench', context=context)
        node = self.node
        self.joints = node.create_publisher(JointState, 'joint_states', QOS)
        self.puck = node.create_publisher(PoseStamped, 'puck_pose', QOS)
        self.goal = node.create_publisher(PointStamped, 'goal_point', QOS)
        self.events = node.create_publisher(String, 'episode_event', QOS)
        self.weights = node.create_publisher(UInt8MultiArray, WEIGHTS_TOPIC, LATCHED_QOS)
        self.lock = threading.Lock()
        self.published = []  # monotonic publish time of each observation
        self.commands = []  # monotonic receipt time of each command
        self.first_seen = {}  # policy version -> receipt time of its first transition
        node.create_subscription(Float64MultiArray, 'command', self._on_command, QOS)
        node.create_subscription(Float64MultiArray, TRANSITIONS_TOPIC, self._on_transition,
                                 STREAM_QOS)

    def _on_command(self, msg):
        with self.lock:
            self.commands.append(time.monotonic())

    def _on_transition(self, msg):
        now = time.monotonic()
        columns, *_ = split_rows(rows_from_message(msg, OBS_DIM, ACTION_DIM), OBS_DIM,
                                 ACTION_DIM)
        for version in columns['policy_version']:
            self.first_seen.setdefault(int(version), now)

    def publish_observation(self, rng):
        """Publish one tick: the three observation topics with one stamp."""
        ns = time.time_ns()
        joints = JointState(name=JOINTS, position=rng.uniform(-1, 1, 3).tolist(),
                            velocity=rng.uniform(-1, 1, 3).tolist(), effort=[0.0] * 3)
        puck, goal = PoseStamped(), PointStamped()
        puck.pose.position.x, puck.pose.position.y = 0.38, 0.0
        puck.pose.orientation.w = 1.0
        goal.point.x, goal.point.y = 0.45, 0.05
        for msg in (joints, puck, goal):
            msg.header.stamp = stamp(ns)
        with self.lock:
            self.published.append(time.monotonic())
        self.joints.publish(joints)
        self.puck.publish(puck)
        self.goal.publish(goal)


def _percentiles(values_ms):
    if not values_ms:
        return None, None
    return float(np.percentile(values_ms, 50)), float(np.percentile(values_ms, 99))


def run_case(robot, rate_hz, seconds, policy, first_version):
    """Publish at rate_hz for `seconds` with a weight swap every second; return the figures."""
    with robot.lock:
        robot.published.clear()
        robot.commands.clear()
    rng = np.random.default_rng(0)
    period = 1.0 / rate_hz
    swaps, version = {}, first_version
    start = time.monotonic()
    next_tick, next_swap = start, start + 1.0
    while time.monotonic() - start < seconds:
        now = time.monotonic()
        if now >= next_swap:
            version += 1
            robot.weights.publish(bytes_message(policy_to_bytes(policy, version, version)))
            swaps[version] = time.monotonic()
            next_swap += 1.0
        if now >= next_tick:
            robot.publish_observation(rng)
            next_tick += period
            if next_tick < now:  # this thread itself fell behind: skip, do not burst
                next_tick = now + period
        time.sleep(max(0.0, min(next_tick, next_swap) - time.monotonic()))
    time.sleep(0.5)  # the last commands and transitions arrive
    with robot.lock:
        published, commands = np.array(robot.published), np.array(robot.commands)
    latencies, missed = [], 0
    for i, t in enumerate(published):
        end = published[i + 1] if i + 1 < len(published) else t + period
        answered = commands[(commands >= t) & (commands < end)]
        if answered.size:
            latencies.append((answered[0] - t) * 1e3)
        else:
            missed += 1
    swap_ms = [(robot.first_seen[v] - t) * 1e3 for v, t in swaps.items() if v in robot.first_seen]
    p50, p99 = _percentiles(latencies)
    swap_p50, swap_p99 = _percentiles(swap_ms)
    elapsed = published[-1] - published[0] if len(published) > 1 else float('nan')
    return {'target_hz': rate_hz, 'rate_hz': round((len(published) - 1) / elapsed, 1),
            'observations': len(published), 'commands': len(commands),
            'p50_ms': p50, 'p99_ms': p99, 'max_ms': max(latencies) if latencies else None,
            'missed_ticks': missed, 'swaps': len(swaps), 'swaps_seen': len(swap_ms),
            'swap_p50_ms': swap_p50, 'swap_p99_ms': swap_p99}, version


def main(argv=None) -> int:
    """Run the benchmark; print a report and, with --json, one JSON line last."""
    parser = argparse.ArgumentParser(prog='csil-ros bench latency', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--seconds', type=float, default=30.0, help='seconds per rate')
    parser.add_argument('--rates', type=float, nargs='+', default=[100.0, 500.0])
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)

    domain = 150 + os.getpid() % 50
    ros_env = {'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    os.environ.update(ros_env)
    logs = ProcessGroup(tempfile.mkdtemp(prefix='csil-latency-'), ros_env)
    logs.start(NodeSpec('policy', 'csil_ros.nodes.policy_node', [
        '-p', 'contract:=push', '-p', 'trigger:=observation', '-p', 'torch_threads:=1']))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    robot = RobotStandIn(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(robot.node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    torch.manual_seed(0)
    policy = build_policy(OBS_DIM, ACTION_DIM, PolicyConfig())
    cases = []
    try:
        robot.weights.publish(bytes_message(policy_to_bytes(policy, 1, 0)))
        deadline = time.monotonic() + 60
        while robot.joints.get_subscription_count() == 0 or 1 not in robot.first_seen:
            if time.monotonic() > deadline or logs.dead():
                raise RuntimeError('the policy node never answered:\n'
                                   + logs.processes[0].tail())
            robot.events.publish(String(data=json.dumps({'event': 'start', 'episode': 0})))
            robot.publish_observation(np.random.default_rng(1))
            time.sleep(0.1)
        version = 1
        for rate in args.rates:
            case, version = run_case(robot, rate, args.seconds, policy, version)
            cases.append(case)
            print(f'{rate:g} Hz: achieved {case["rate_hz"]} Hz, latency p50 {case["p50_ms"]:.2f} '
                  f'ms, p99 {case["p99_ms"]:.2f} ms, missed ticks {case["missed_ticks"]}, '
                  f'swap p50 {case["swap_p50_ms"]} ms over {case["swaps_seen"]} swaps',
                  flush=True)
    finally:
        exits = logs.stop(15.0)
        executor.shutdown()
        robot.node.destroy_node()
        rclpy.try_shutdown(context=context)
    result = {'benchmark': 'latency', 'cases': cases,
              'policy_exit': exits['policy'][0], 'seconds_per_case': args.seconds,
              'targets': {'p99_ms_at_100hz': 2.0, 'missed_ticks_at_100hz': 0,
                          'swap_p50_ms': 100.0}}
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
