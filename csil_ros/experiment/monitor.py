"""
The experiment runner's own rclpy node: listens to episode reports and the learner's status.

Evaluation episodes are grouped into blocks per robot by the collected-step count they report
(evaluation steps are not counted, so every episode of a block carries the same count).
"""

from collections import defaultdict
from dataclasses import dataclass, field

from csil_ros.nodes.messages import (DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, EPISODES_TOPIC,
                                     json_from_message, LEARNER_STATUS_TOPIC,
                                     REPLAY_STATUS_TOPIC, REPORTS_QOS, STATUS_QOS)
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.node import Node
from std_msgs.msg import String

POLICY_STATUS = 'policy: robot '  # the policy nodes' /diagnostics status names start so


@dataclass
class EvaluationBlock:
    """The evaluation episodes of all robots at one collected-step milestone."""

    env_steps: int  # collected environment steps per robot at the milestone
    episodes: list = field(default_factory=list)  # episode report dicts
    updates: int = 0  # learner updates when the block's last episode was reported
    wall_s: float = 0.0  # seconds since the experiment started, at that moment

    def summary(self, robots: int) -> dict:
        """Return the metrics row of the block (the reference loop's CSV fields and more)."""
        returns = np.array([e['return'] for e in self.episodes], dtype=float)
        success = [bool(e.get('success', False)) for e in self.episodes]
        versions = sorted({int(e['policy_version']) for e in self.episodes})
        return {'env_steps': self.env_steps * robots, 'updates': self.updates,
                'wall_s': round(self.wall_s, 1), 'eval_return_mean': float(returns.mean()),
                'eval_return_std': float(returns.std()),
                'eval_success_rate': float(np.mean(success)),
                'policy_version': versions[-1], 'policy_versions': versions,
                'episodes': len(self.episodes)}


class ExperimentMonitor(Node):
    """Collects episode reports of every robot and the latest learner and replay status."""

    def __init__(self, namespaces, clock_start: float, now, context=None):
        """Subscribe to <namespace>/policy/episodes for each robot and the status topics."""
        super().__init__('experiment', context=context)
        self.now, self.clock_start = now, clock_start
        self.learner_status, self.replay_status = {}, {}
        self.collected = defaultdict(int)  # robot -> collected steps, from its reports
        self.episodes = defaultdict(int)  # robot -> finished collection episodes
        self.blocks = {}  # env_steps -> EvaluationBlock
        self.bad_reports = 0
        self.published = {}  # robot (str) -> transitions its policy node published (diagnostics)
        for namespace in namespaces:
            topic = f'{namespace}/{EPISODES_TOPIC}' if namespace else EPISODES_TOPIC
            self.create_subscription(String, topic, self._on_episode, REPORTS_QOS)
        self.create_subscription(String, LEARNER_STATUS_TOPIC, self._on_learner, STATUS_QOS)
        self.create_subscription(String, REPLAY_STATUS_TOPIC, self._on_replay, STATUS_QOS)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                 DIAGNOSTICS_QOS)

    def _parse(self, msg):
        try:
            return json_from_message(msg)
        except ValueError:
            self.bad_reports += 1
            return None

    def _on_learner(self, msg):
        self.learner_status = self._parse(msg) or self.learner_status

    def _on_replay(self, msg):
        self.replay_status = self._parse(msg) or self.replay_status

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.startswith(POLICY_STATUS):
                values = {kv.key: kv.value for kv in status.values}
                if values.get('transitions', '').isdigit():
                    self.published[status.name[len(POLICY_STATUS):]] = int(values['transitions'])

    def lost(self) -> dict:
        """
        Return {robot: transitions published - stored} (exact once the robots stopped).

        None before a replay status arrived.
        """
        stored = self.replay_status.get('per_robot')
        if not isinstance(stored, dict):
            return None
        return {robot: count - int(stored.get(robot, 0))
                for robot, count in sorted(self.published.items())}

    def _on_episode(self, msg):
        report = self._parse(msg)
        if report is None:
            return
        robot, steps = int(report['robot']), int(report['env_steps'])
        self.collected[robot] = max(self.collected[robot], steps)
        if not report.get('evaluation'):
            self.episodes[robot] += 1
            return
        block = self.blocks.setdefault(steps, EvaluationBlock(steps))
        block.episodes.append(report)
        block.updates = int(self.learner_status.get('updates', 0))
        block.wall_s = self.now() - self.clock_start

    def complete_blocks(self, robots: int, episodes_per_robot: int) -> list:
        """Return the blocks every robot has finished, in step order."""
        return [self.blocks[s] for s in sorted(self.blocks)
                if len(self.blocks[s].episodes) >= robots * episodes_per_robot]
