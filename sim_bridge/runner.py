"""
One task behind a command interface: command checks, stepping and the episode's tally.

The bridge node and the demonstration recorder both drive their task through ``TaskRunner``,
so a recorded bag and the live bridge agree on what a command does (physical units, clamped to
the task's bounds, refused when malformed), when an episode ends and what its end event says.
No ROS here: the same code runs in the recorder, the node and tests.
"""

from dataclasses import dataclass, field

import numpy as np

from sim_bridge.tasks import make_task


@dataclass
class CommandCounts:
    """What happened to the commands received so far (for diagnostics and tests)."""

    applied: int = 0  # commands that stepped the task (clamped ones included)
    clamped: int = 0  # commands with a value outside the bounds, saturated and applied
    wrong_length: int = 0  # refused: not one value per actuated joint
    non_finite: int = 0  # refused: a NaN or inf value
    mislabelled: int = 0  # refused: the layout names other joints or another order

    @property
    def refused(self) -> int:
        """Return the number of commands that were not applied."""
        return self.wrong_length + self.non_finite + self.mislabelled


@dataclass
class Episode:
    """The running tally of one episode, and its start and end events."""

    number: int  # 0-based, counted from the start of the node or recording
    has_success: bool  # whether the task reports success (push) or only a return (locomotion)
    steps: int = 0  # control steps taken
    total_return: float = 0.0  # undiscounted sum of the task's (logging-only) reward
    success: bool = False  # info['success'] at the last step
    terminated: bool = False  # a real terminal state (a fall)
    truncated: bool = False  # time limit, or ended early by a reset request
    ended: bool = False  # no more steps belong to this episode

    def start_event(self) -> dict:
        """Return the fields of the episode_event 'start' message."""
        return {'event': 'start', 'episode': self.number}

    def end_event(self) -> dict:
        """Return the fields of the episode_event 'end' message (success null: no signal)."""
        return {'event': 'end', 'episode': self.number,
                'success': bool(self.success) if self.has_success else None,
                'return': float(self.total_return), 'terminated': bool(self.terminated),
                'truncated': bool(self.truncated), 'steps': int(self.steps)}


@dataclass
class TaskRunner:
    """
    A task env stepped with physical commands (rad/s, N m: what a ROS command carries).

    ``reset()`` starts the next episode (the first one from ``seed``), ``check(values)``
    returns the command to apply or the reason it is refused, ``step(physical)`` advances one
    control step and returns True when the episode ended (terminated or time limit).
    """

    task: str  # sim_bridge.tasks name
    seed: int  # seeds the first reset; later resets continue its generator
    env: object = field(init=False)  # the task env (gymnasium.Env with the task interface)
    episode: Episode = field(init=False, default=None)  # the current episode
    observation: np.ndarray = field(init=False, default=None)  # the env's latest observation
    counts: CommandCounts = field(init=False, default_factory=CommandCounts)
    total_steps: int = field(init=False, default=0)  # control steps over every episode

    def __post_init__(self):
        """Build the env; ValueError names the known tasks when the name is unknown."""
        self.env = make_task(self.task)
        bounds = self.env.action_bounds
        self.low, self.high = np.asarray(bounds.low), np.asarray(bounds.high)
        self.joint_label = ','.join(self.env.joint_names)

    @property
    def action_dim(self) -> int:
        """Return the number of command values (one per actuated joint)."""
        return len(self.low)

    def reset(self):
        """Start the next episode; return its first observation."""
        if self.episode is None:
            self.observation, _ = self.env.reset(seed=self.seed)
            self.env.action_space.seed(self.seed)
            number = 0
        else:
            self.observation, _ = self.env.reset()
            number = self.episode.number + 1
        self.episode = Episode(number, bool(getattr(self.env, 'has_success', False)))
        return self.observation

    def end_early(self):
        """End the current episode by request (a reset before its end): it counts as truncated."""
        self.episode.truncated = True
        self.episode.ended = True

    def check(self, values, label=''):
        """
        Return (physical command to apply, '') or (None, reason it is refused).

        ``label`` is the command layout's first dimension label: empty, or the joint names
        separated by commas in ``joint_names`` order. Out-of-bound values are clamped (counted).
        """
        values = np.asarray(values, dtype=np.float64)
        if label and label != self.joint_label:
            self.counts.mislabelled += 1
            return None, (f'the layout labels the values {label!r}, expected '
                          f'{self.joint_label!r}')
        if values.shape != (self.action_dim,):
            self.counts.wrong_length += 1
            return None, f'{values.size} values, expected {self.action_dim} ({self.joint_label})'
        if not np.all(np.isfinite(values)):
            self.counts.non_finite += 1
            return None, f'non-finite values {values.tolist()}'
        clamped = np.clip(values, self.low, self.high)
        if np.any(clamped != values):
            self.counts.clamped += 1
        return clamped, ''

    def step(self, physical) -> bool:
        """Apply a checked physical command for one control step; return True at the end."""
        unit = (2.0 * (physical - self.low) / (self.high - self.low) - 1.0)
        self.observation, reward, terminated, truncated, info = self.env.step(unit)
        episode = self.episode
        episode.steps += 1
        episode.total_return += float(reward)
        episode.success = bool(info.get('success', False))
        episode.terminated, episode.truncated = bool(terminated), bool(truncated)
        episode.ended = episode.terminated or episode.truncated
        self.counts.applied += 1
        self.total_steps += 1
        return episode.ended

    def robot_state(self):
        """Return the state the bridge publishes (the task env's state dict)."""
        return self.env.robot_state()
