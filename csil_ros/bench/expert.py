"""
`csil-ros bench expert`: a task's expert against a random policy, and the bridge's step rate.

Evaluates the task's expert (scripted for push; tasks without an expert yet are said so and only
the random policy is evaluated) and a uniformly random policy over --episodes seeded episodes:
success rate where the task has one, mean and std of the return. Then the control-step
throughput of the bridge node in lockstep mode, over DDS: the node runs in its own process and a
client here answers every joint state with a command (one control step per round trip), against
the raw step rate of the same task env in this process (env.step with random actions, no ROS).
The node and the client use their own ROS domain with host-only discovery.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from sim_bridge.tasks import (check_expert_style, DEFAULT_TASK, expert_generator, EXPERT_STYLES,
                              make_expert, make_task, TASK_NAMES)
from std_msgs.msg import Float64MultiArray, String


def evaluate(task, episodes, seed, policy, expert_style='teleoperator'):
    """Return (policy name, returns, successes or None) of 'expert' or 'random' on the task."""
    env = make_task(task)
    env.action_space.seed(seed)
    expert = make_expert(task, env, expert_style) if policy == 'expert' else None
    name = type(expert).__name__ if expert else 'uniform random'
    rng = expert_generator(seed)  # the recorder's stream, not the env's
    returns, successes = [], []
    for episode in range(episodes):
        observation, info = env.reset(seed=seed if episode == 0 else None)
        if expert:
            expert.reset(rng)
        total, done = 0.0, False
        while not done:
            action = expert.act(observation) if expert else env.action_space.sample()
            observation, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
        successes.append(bool(info.get('success', False)))
    return name, returns, (successes if getattr(env, 'has_success', False) else None)


def raw_step_rate(task, steps, seed=0):
    """Return control steps per second of the task env in this process, random actions."""
    env = make_task(task, seed=seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, env.action_space.shape[0]))
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


class _Client:
    """A plain rclpy client that counts the bridge's joint states and episode starts."""

    def __init__(self, context, action_dim):
        self.node = rclpy.create_node('bench_expert_client', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.answers = self.starts = 0
        self.node.create_subscription(JointState, 'joint_states', self._on_joints, 10)
        self.node.create_subscription(String, 'episode_event', self._on_event, 10)
        self.publisher = self.node.create_publisher(Float64MultiArray, 'command', 10)
        self.command = Float64MultiArray(data=[0.0] * action_dim)

    def _on_joints(self, _):
        self.answers += 1

    def _on_event(self, msg):
        self.starts += json.loads(msg.data)['event'] == 'start'

    def round_trips(self, count, deadline):
        """Send ``count`` commands, each after the answer to the previous one arrived."""
        for _ in range(count):
            seen = self.answers
            self.publisher.publish(self.command)
            while self.answers == seen:
                if time.monotonic() > deadline:
                    raise RuntimeError('the bridge node stopped answering commands')
                self.executor.spin_once(timeout_sec=1.0)


def bridge_step_rate(task, action_dim, steps, domain_id, timeout=60.0):
    """Return lockstep control steps per second through DDS, a client here driving the node."""
    ros_env = {'ROS_DOMAIN_ID': str(domain_id), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    saved = {key: os.environ.get(key) for key in ros_env}
    os.environ.update(ros_env)  # this process's client reads them when its context starts
    process = subprocess.Popen(
        [sys.executable, '-m', 'sim_bridge.node', '--ros-args', '-p', f'task:={task}',
         '-p', 'mode:=lockstep', '-p', 'republish_period_s:=0.1'],
        env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        client = _Client(context, action_dim)
        deadline = time.monotonic() + timeout
        while not client.answers or client.publisher.get_subscription_count() == 0:
            if process.poll() is not None:
                raise RuntimeError(f'the bridge node exited: {process.communicate()[1]}')
            if time.monotonic() > deadline:
                raise RuntimeError(f'no joint state from the bridge node within {timeout:g} s')
            client.executor.spin_once(timeout_sec=0.05)
        client.round_trips(50, deadline + timeout)  # warm-up: discovery settled, caches hot
        begin, starts = time.perf_counter(), client.starts
        client.round_trips(steps, deadline + timeout + steps)
        elapsed = time.perf_counter() - begin
        # A command after an episode's end starts the next one instead of stepping.
        return (steps - (client.starts - starts)) / elapsed
    finally:
        rclpy.try_shutdown(context=context)
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key)
            else:
                os.environ[key] = value
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _stats(values):
    return (float(np.mean(values)), float(np.std(values))) if values else (None, None)


def run(task, episodes, seed, raw_steps, bridge_steps, domain_id, expert_style='teleoperator'):
    """Measure and return the report (dict)."""
    report = {'task': task, 'episodes': episodes, 'seed': seed, 'expert_style': expert_style}
    try:
        report['expert'], returns, successes = evaluate(task, episodes, seed, 'expert',
                                                        expert_style)
    except ValueError as err:  # no expert for this task yet
        returns, successes = [], None
        report['expert'], report['note'] = None, f'{err}; only the random policy is evaluated'
    report['expert_return'], report['expert_return_std'] = _stats(returns)
    _, random_returns, random_successes = evaluate(task, episodes, seed, 'random')
    report['random_return'], report['random_return_std'] = _stats(random_returns)
    if random_successes is not None:
        report['expert_success'] = float(np.mean(successes)) if successes else None
        report['random_success'] = float(np.mean(random_successes))
    report['raw_steps_per_s'] = raw_step_rate(task, raw_steps, seed)
    report['bridge_lockstep_steps_per_s'] = None
    if bridge_steps:
        action_dim = make_task(task).action_space.shape[0]
        report['bridge_lockstep_steps_per_s'] = bridge_step_rate(
            task, action_dim, bridge_steps, domain_id)
        report['bridge_fraction_of_raw'] = (report['bridge_lockstep_steps_per_s']
                                            / report['raw_steps_per_s'])
    return report


def main(argv=None) -> int:
    """Entry point of `csil-ros bench expert`."""
    parser = argparse.ArgumentParser(prog='csil-ros bench expert', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--task', default=DEFAULT_TASK, choices=TASK_NAMES,
                        help=f'task (default {DEFAULT_TASK})')
    parser.add_argument('--episodes', type=int, default=50, help='episodes per policy')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--raw-steps', type=int, default=5000, help='env steps timed (no ROS)')
    parser.add_argument('--bridge-steps', type=int, default=2000,
                        help='lockstep round trips timed through the bridge (0: skip)')
    parser.add_argument('--domain-id', type=int, default=100 + os.getpid() % 100,
                        help='ROS domain of the bridge and its client (default 100 + pid %% 100)')
    parser.add_argument('--expert-style', choices=sorted(EXPERT_STYLES), default='teleoperator',
                        help="push's demonstrator (record-demos --expert-style)")
    parser.add_argument('--json', action='store_true', help='JSON object as the last line')
    args = parser.parse_args(argv)
    try:
        check_expert_style(args.task, args.expert_style)
    except ValueError as err:  # a style the task's expert lacks: nothing to evaluate
        print(f'bench expert: error: {err}', file=sys.stderr)
        return 1
    try:
        report = run(args.task, args.episodes, args.seed, args.raw_steps, args.bridge_steps,
                     args.domain_id, args.expert_style)
    except RuntimeError as err:
        print(f'bench expert: error: {err}', file=sys.stderr)
        return 1
    if report['expert'] is None:
        print(f'{args.task}: {report["note"]}')
    else:
        success = (f', success {report["expert_success"]:.0%}'
                   if 'expert_success' in report else '')
        print(f'{args.task} expert ({report["expert"]}): return {report["expert_return"]:.2f} '
              f'+- {report["expert_return_std"]:.2f}{success} over {args.episodes} episodes')
    success = f', success {report["random_success"]:.0%}' if 'random_success' in report else ''
    print(f'{args.task} random policy: return {report["random_return"]:.2f} '
          f'+- {report["random_return_std"]:.2f}{success}')
    print(f'raw env steps: {report["raw_steps_per_s"]:.0f}/s')
    if report['bridge_lockstep_steps_per_s'] is not None:
        print(f'bridge lockstep through DDS: {report["bridge_lockstep_steps_per_s"]:.0f} steps/s'
              f' ({report["bridge_fraction_of_raw"]:.1%} of the raw rate)')
    if args.json:
        print(json.dumps(report))
    return 0
