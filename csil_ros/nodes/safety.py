"""
What the policy node sends: commands kept within bounds and rate, and the safe behaviour.

No ROS here (the policy node calls it; tests drive it directly). ``CommandGuard`` turns the
policy's action in [-1, 1] into the physical command that goes out: clamped to the contract's
bounds (counted), limited to `max_change` physical units away from the last command sent
(counted; 0 = no limit; the first command has no reference and is not limited), and refused if
it is not finite. When the node must not compute a command (a bad or stale observation, a
non-finite action), ``fallback`` says what the robot gets instead:

* ``hold``: the last command sent, again (nothing before the first one);
* ``fixed``: the safe command, exactly as configured (not rate-limited: a stop is never
  delayed);
* ``silent``: nothing.
"""

from collections import Counter

from csil_ros.core.spaces import ActionBounds
import numpy as np

SAFE_BEHAVIOURS = ('hold', 'fixed', 'silent')


def safe_command_values(values, bounds: ActionBounds) -> np.ndarray:
    """
    Return the safe command as a float64 vector of the command's size, or raise ValueError.

    One value stands for every dimension; otherwise one per dimension, finite and within the
    bounds (a safe command the robot would clamp is not the one the user meant).
    """
    values = np.asarray(list(values), dtype=np.float64)
    if values.size == 1:
        values = np.full(bounds.dim, values[0])
    if values.shape != (bounds.dim,):
        raise ValueError(f'safe_command has {values.size} values; the command has {bounds.dim}')
    low, high = np.asarray(bounds.low), np.asarray(bounds.high)
    if not np.all(np.isfinite(values)) or np.any(values < low) or np.any(values > high):
        raise ValueError(f'safe_command {values.tolist()} is not within the bounds '
                         f'{list(bounds.low)} .. {list(bounds.high)}')
    return values


class CommandGuard:
    """The last line before the command topic (module docstring)."""

    def __init__(self, bounds: ActionBounds, behaviour: str, safe_command, max_change: float):
        """Check the settings; raise ValueError if they cannot be applied."""
        if behaviour not in SAFE_BEHAVIOURS:
            raise ValueError(f"safe_behaviour must be one of {', '.join(SAFE_BEHAVIOURS)}, "
                             f'got {behaviour!r}')
        if not (np.isfinite(max_change) and max_change >= 0.0):
            raise ValueError(f'max_command_change must be >= 0, got {max_change}')
        self.bounds, self.behaviour, self.max_change = bounds, behaviour, float(max_change)
        self.safe = safe_command_values(safe_command, bounds)
        self.last = None  # the last physical command sent, float64
        self.counts = Counter()  # clamped, rate_limited, non_finite_actions, safe_commands

    def command(self, action):
        """
        Return (physical command, executed action) for a policy action, or (None, None).

        The executed action is `action` itself (float32) unless clamping or the rate limit
        changed the command; then it is the command mapped back to [-1, 1], so a recorded
        transition holds what the robot did. None: the action is not finite (counted).
        """
        action = np.asarray(action, dtype=np.float32)
        if not np.all(np.isfinite(action)):
            self.counts['non_finite_actions'] += 1
            return None, None
        changed = bool(np.any(np.abs(action) > 1.0))
        if changed:
            self.counts['clamped'] += 1
        physical = self.bounds.from_unit(action)
        if self.max_change > 0.0 and self.last is not None:
            limited = np.clip(physical, self.last - self.max_change,
                              self.last + self.max_change)
            if not np.array_equal(limited, physical):
                self.counts['rate_limited'] += 1
                physical, changed = limited, True
        self.last = physical
        if changed:
            action = self.bounds.to_unit(physical).astype(np.float32)
        return physical, action

    def fallback(self):
        """Return the safe behaviour's physical command, or None when nothing is to be sent."""
        if self.behaviour == 'fixed':
            self.last = self.safe.copy()
        elif self.behaviour == 'silent' or self.last is None:
            return None
        self.counts['safe_commands'] += 1
        return self.last.copy()
