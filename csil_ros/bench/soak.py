"""
`csil-ros bench soak`: the whole node suite for a long time; memory, lost transitions, rates.

The experiment runner runs the push experiment (config/experiment_push.yaml) in
lockstep with K bridge + policy pairs feeding one replay node and one learner, with short
pretraining (--pretrain-steps of BC and of critic pretraining) so that the time goes to the
online phase, and a wall-clock budget of N minutes (experiment.wall_budget_s): then the bridges
are stopped, the counts settle and every node is stopped. Meanwhile this program samples the
resident memory (VmRSS of /proc/<pid>/status) of the runner and of every node about every
--sample-s seconds, and follows the policy nodes' /diagnostics and the learner's status.

Reported: per process, the RSS growth (mean of the last third of the samples minus the mean
of the first third, counting the samples from the first published transition on: imports and
pretraining are not growth; the learner's online replay grows until it holds
learner.replay.online_capacity transitions, so its growth is flat only once that is reached);
per robot, transitions published by its policy node vs stored by the replay node (`lost` must
be 0) and environment steps per second; learner updates per second. With --json the last line
is one JSON object with `minutes`, `robots`, `transitions_sent`, `transitions_stored`, `lost`,
`lost_transitions` (per robot), `rss_growth_mb` (per process), `steps_per_s` (per robot) and
more.
"""

import argparse
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time

from csil_ros.experiment.config_files import write_changed
from csil_ros.experiment.monitor import POLICY_STATUS
from csil_ros.nodes.messages import (DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, json_from_message,
                                     LEARNER_STATUS_TOPIC, STATUS_QOS)
from csil_ros.nodes.paths import config_file
from diagnostic_msgs.msg import DiagnosticArray
import rclpy
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String

MODULE_NAMES = {'csil_ros.nodes.policy_node': 'policy', 'sim_bridge.node': 'sim_bridge',
                'csil_ros.nodes.replay_node': 'replay', 'csil_ros.nodes.learner_node': 'learner'}
SETTLE_MARGIN_S = 600.0  # runner timeout beyond the wall budget: pretraining, settling, exit


def parameter_file(path: Path, robots: int, minutes: float, pretrain_steps: int) -> Path:
    """Write the soak's parameter file (the push experiment, changed) to `path`."""
    changes = {
        'experiment': {'robots': robots, 'wall_budget_s': minutes * 60.0,
                       'timeout_s': minutes * 60.0 + SETTLE_MARGIN_S},
        'learner': {'bc': {'steps': pretrain_steps},
                    'critic_pretrain': {'steps': pretrain_steps},
                    'min_online_transitions': min(pretrain_steps, 1000)},
        # Collect until the wall budget ends the run; a short evaluation every 2000 steps.
        'policy': {'max_env_steps': 2**31 - 1, 'eval_every_steps': 2000, 'eval_episodes': 2}}
    return write_changed(config_file('experiment_push'), changes, path)


def process_name(cmdline: list) -> str:
    """Return 'policy_1', 'sim_bridge_0', 'replay', ... for a node's command line."""
    if '-m' not in cmdline:
        return ''
    kind = MODULE_NAMES.get(cmdline[cmdline.index('-m') + 1], '')
    if kind in ('policy', 'sim_bridge'):
        spaces = [a.split('/robot_')[-1] for a in cmdline if a.startswith('__ns:=/robot_')]
        return f'{kind}_{spaces[0] if spaces else 0}'
    return kind


def rss_mb(pid: int):
    """Return the resident memory of `pid` in MB (VmRSS), or None if it is gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def node_processes(runner_pid: int) -> dict:
    """Return {name: pid} of the runner's children (from /proc) and the runner itself."""
    found = {'runner': runner_pid}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if int((entry / 'stat').read_text().rsplit(')', 1)[1].split()[1]) != runner_pid:
                continue
            cmdline = (entry / 'cmdline').read_bytes().decode(errors='replace').split('\0')
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
        name = process_name(cmdline)
        if name:
            found[name] = int(entry.name)
    return found


class Follower:
    """This program's rclpy node: the policy nodes' transition counts, the learner's updates."""

    def __init__(self, domain: int):
        """Start a context on the experiment's domain and spin it in a thread."""
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('soak', context=self.context)
        self.lock = threading.Lock()
        self.transitions, self.updates = {}, 0  # robot -> published; learner updates
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                      DIAGNOSTICS_QOS)
        self.node.create_subscription(String, LEARNER_STATUS_TOPIC, self._on_learner,
                                      STATUS_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.startswith(POLICY_STATUS):
                values = {kv.key: kv.value for kv in status.values}
                if values.get('transitions', '').isdigit():
                    with self.lock:
                        self.transitions[status.name[len(POLICY_STATUS):]] = int(
                            values['transitions'])

    def _on_learner(self, msg):
        try:
            updates = int(json_from_message(msg).get('updates', 0))
        except (ValueError, TypeError):
            return
        with self.lock:
            self.updates = updates

    def snapshot(self):
        """Return ({robot: transitions published}, learner updates) now."""
        with self.lock:
            return dict(self.transitions), self.updates

    def close(self):
        """Stop spinning, wait for the spinning thread, then shut the context down."""
        # A thread still inside the executor's wait when the interpreter exits aborts the
        # process ('terminate called without an active exception'): it must end first.
        self.executor.shutdown(timeout_sec=5.0)
        self.thread.join(timeout=10.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def growth(samples: list) -> float:
    """Return mean(last third) - mean(first third) of a list of numbers (0 for fewer than 3)."""
    if len(samples) < 3:
        return 0.0
    third = len(samples) // 3
    return sum(samples[-third:]) / third - sum(samples[:third]) / third


def rate(points: list) -> float:
    """Return the count per second of (time, count) points, between its first and last change."""
    changes = [i for i in range(1, len(points)) if points[i][1] != points[i - 1][1]]
    if not changes:
        return 0.0
    (t0, c0), (t1, c1) = points[changes[0] - 1], points[changes[-1]]
    return (c1 - c0) / max(t1 - t0, 1e-9)


def summarise(samples: list, summary: dict, minutes: float, robots: int, wall_s: float) -> dict:
    """Return the report of the sampled run and the runner's summary."""
    # Memory from the first published transition on: imports and pretraining are not growth.
    steady = next((i for i, s in enumerate(samples) if any(s['transitions'].values())),
                  len(samples))
    names = sorted({name for sample in samples for name in sample['rss_mb']})
    memory = {name: [s['rss_mb'][name] for s in samples[steady:] if name in s['rss_mb']]
              for name in names}
    memory = {name: values for name, values in memory.items() if values}
    sent = {str(k): int((summary.get('published_transitions') or {}).get(str(k), 0))
            for k in range(robots)}
    per_robot = (summary.get('replay_status') or {}).get('per_robot') or {}
    stored = {robot: int(per_robot.get(robot, 0)) for robot in sent}
    steps = {robot: round(rate([(s['t'], s['transitions'].get(robot, 0)) for s in samples]), 2)
             for robot in sent}
    return {
        'benchmark': 'soak', 'minutes': minutes, 'robots': robots, 'wall_s': round(wall_s, 1),
        'ended_by': summary.get('ended_by'), 'error': summary.get('error'),
        'transitions_sent': sum(sent.values()), 'transitions_stored': sum(stored.values()),
        'lost': sum(sent.values()) - sum(stored.values()),
        'lost_transitions': {robot: sent[robot] - stored[robot] for robot in sent},
        'sent_per_robot': sent, 'stored_per_robot': stored,
        'duplicates': (summary.get('replay_status') or {}).get('duplicates'),
        'gaps': (summary.get('replay_status') or {}).get('gaps'),
        'rss_growth_mb': {name: round(growth(values), 1) for name, values in memory.items()},
        'rss_mb_first_last': {name: [round(values[0], 1), round(values[-1], 1)]
                              for name, values in memory.items()},
        'steps_per_s': steps,
        'updates_per_s': round(rate([(s['t'], s['updates']) for s in samples]), 2),
        'learner_updates': int((summary.get('learner_status') or {}).get('updates', 0)),
        'samples': len(samples), 'steady_samples': len(samples) - steady}


def main(argv=None) -> int:
    """Run the soak; print a report and, with --json, one JSON line last."""
    parser = argparse.ArgumentParser(prog='csil-ros bench soak', description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--minutes', type=float, default=60.0, help='wall-clock budget')
    parser.add_argument('--robots', type=int, default=4, help='bridge + policy pairs')
    parser.add_argument('--sample-s', type=float, default=10.0, help='RSS sampling period, s')
    parser.add_argument('--pretrain-steps', type=int, default=1000,
                        help='BC steps and critic pretraining steps')
    parser.add_argument('--run-dir', help='run folder (default: a new temporary folder)')
    parser.add_argument('--domain-id', type=int, default=230 + os.getpid() % 3)
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)
    root = Path(args.run_dir or tempfile.mkdtemp(prefix='csil-soak-'))
    root.mkdir(parents=True, exist_ok=True)
    params = parameter_file(root / 'soak.yaml', args.robots, args.minutes, args.pretrain_steps)
    run_dir = root / 'run'
    os.environ.update({'ROS_DOMAIN_ID': str(args.domain_id),
                       'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'})
    follower = Follower(args.domain_id)
    start = time.monotonic()
    runner = subprocess.Popen(
        [sys.executable, '-m', 'csil_ros.experiment.cli', '--config', str(params),
         '--run-dir', str(run_dir), '--domain-id', str(args.domain_id), '--no-progress'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output = []
    reader = threading.Thread(target=lambda: output.extend(runner.stdout), daemon=True)
    reader.start()
    samples = []
    try:
        while runner.poll() is None:
            transitions, updates = follower.snapshot()
            rss = {name: rss_mb(pid) for name, pid in node_processes(runner.pid).items()}
            samples.append({'t': time.monotonic() - start, 'transitions': transitions,
                            'updates': updates,
                            'rss_mb': {k: v for k, v in rss.items() if v is not None}})
            deadline = time.monotonic() + args.sample_s
            while runner.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
    except KeyboardInterrupt:
        runner.send_signal(signal.SIGINT)
    finally:
        code = runner.wait()
        reader.join(timeout=10.0)
        follower.close()
    wall_s = time.monotonic() - start
    summary_path = run_dir / 'summary.json'
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    result = summarise(samples, summary, args.minutes, args.robots, wall_s)
    result.update({'runner_exit': code, 'run_dir': str(run_dir)})
    print(''.join(output[-20:]).rstrip())
    print(f'soak: {args.robots} robots, {wall_s / 60:.1f} min, {result["samples"]} samples; '
          f'transitions sent {result["transitions_sent"]}, stored '
          f'{result["transitions_stored"]}, lost {result["lost"]}; steps/s per robot '
          f'{result["steps_per_s"]}; learner updates/s {result["updates_per_s"]}\n'
          f'RSS growth (MB, last third - first third): {result["rss_growth_mb"]}', flush=True)
    if args.json:
        print(json.dumps(result))
    return 0 if code == 0 and result['lost'] == 0 else 1


if __name__ == '__main__':
    raise SystemExit(main())
