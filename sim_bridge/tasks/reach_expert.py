"""
Scripted teleoperator for the 'reach' task: operational-space control to the target, then hold.

The fingertip velocity points at the target, capped at a per-episode speed;
push_expert.joint_velocity turns it into joint velocities, with a null-space pull to one of two
wrist postures drawn per episode (two ways to hold the same fingertip position). Human-like
traits: low-pass action noise that fades near the target (a careful final approach), and
short pauses on the way.
"""

import numpy as np
from sim_bridge.tasks import reach
from sim_bridge.tasks.push_expert import joint_velocity

SPEED_RANGE = (0.15, 0.30)  # m/s, the per-episode approach speed
POSTURES = (np.array([1.4, 1.0]), np.array([1.0, 0.3]))  # elbow, wrist, rad
POSITION_GAIN = 4.0  # 1/s, fingertip velocity per metre of error
NOISE_FADE_DISTANCE = 0.05  # m: the noise scales with min(1, distance / this)


class ReachExpert:
    """Noisy scripted teleoperator for ``ReachTask``; ``act`` maps an observation to [-1, 1]^3."""

    def __init__(self, env, rng=None, noise_std=0.08, noise_smoothing=0.7, pause_prob=0.02):
        """Keep the env's action bounds and the noise settings; draw the first episode."""
        self._bounds = env.unwrapped.action_bounds
        self.noise_std, self.noise_smoothing, self.pause_prob = (
            noise_std, noise_smoothing, pause_prob)
        self.reset(rng)

    def reset(self, rng=None):
        """Start a new episode; ``rng`` is a numpy Generator, an int seed or None."""
        self._rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._speed = self._rng.uniform(*SPEED_RANGE)
        self._posture = POSTURES[int(self._rng.integers(len(POSTURES)))]
        self._noise = np.zeros(3)
        self._pause_left = 0

    def act(self, obs):
        """Return the unit-space joint-velocity action for observation ``obs``."""
        obs = np.asarray(obs, dtype=np.float64)
        q = obs[reach.OBS_JOINT_POS]
        error = obs[reach.OBS_TARGET_FROM_TIP]
        distance = float(np.linalg.norm(error))
        velocity = POSITION_GAIN * error
        speed = np.linalg.norm(velocity)
        velocity = velocity * min(1.0, self._speed / max(speed, 1e-9))
        unit = self._bounds.to_unit(joint_velocity(q, velocity, self._posture))
        if self._pause_left > 0:
            self._pause_left -= 1
            unit = np.zeros(3)
        elif distance > NOISE_FADE_DISTANCE and self._rng.random() < self.pause_prob:
            self._pause_left = int(self._rng.integers(2, 6))
        a = self.noise_smoothing
        self._noise = a * self._noise + np.sqrt(1 - a * a) * self._rng.normal(
            0.0, self.noise_std, 3)
        fade = min(1.0, distance / NOISE_FADE_DISTANCE)
        return np.clip(unit + fade * self._noise, -1.0, 1.0).astype(np.float32)
